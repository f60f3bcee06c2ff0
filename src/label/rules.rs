//! Rule files (`tasks/<Task>.yaml`) → a validated [`Task`]. Every error carries file:line:column.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use serde::Deserialize;

pub use super::expr::ExprSrc;
use super::expr::{self, Ast};
use super::locate::{yaml_error, RuleError};
pub use super::primitives::{Kind, StepDef};
use super::primitives::{Test, TestUse, RETIRED, RETIRED_KEYS};
use super::signals::{Labeler, UNITS};

/// A task parameter: numbers feed expressions, strings fill `{name}` in event names. A number
/// written `{value: 255, tunable: {min: 240, max: 280}}` may be fitted to marks
/// (`unimem label --fit`).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(untagged)]
pub enum Param {
    Num(f64),
    Text(String),
    Tunable(TunableParam),
}

impl Param {
    pub fn number(&self) -> Option<f64> {
        match self {
            Param::Num(v) => Some(*v),
            Param::Tunable(t) => Some(t.value),
            Param::Text(_) => None,
        }
    }
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TunableParam {
    pub value: f64,
    pub tunable: Range,
}

/// The values `--fit` may try: `[min, max]`, every `step` (default: 1 for whole numbers,
/// else a twentieth of the range).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Range {
    pub min: f64,
    pub max: f64,
    #[serde(default)]
    pub step: Option<f64>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EventDef {
    pub id: i64,
    pub name: String,
    pub phrase: String,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WindowDef {
    pub back: ExprSrc,
    pub forward: ExprSrc,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HistoryDef {
    /// `after_window` (forward + 1, the default) or an expression
    #[serde(default)]
    pub delay: Option<ExprSrc>,
    /// per-event overrides of `delay`
    #[serde(default)]
    pub delays: BTreeMap<String, ExprSrc>,
    #[serde(default = "d_prefix")]
    pub prefix: String,
    #[serde(default = "d_sep")]
    pub separator: String,
    #[serde(default = "d_none")]
    pub none: String,
}

fn d_prefix() -> String {
    super::history::HistoryFormat::default().prefix
}
fn d_sep() -> String {
    super::history::HistoryFormat::default().separator
}
fn d_none() -> String {
    super::history::HistoryFormat::default().none
}

impl HistoryDef {
    /// The format the labeler renders this task's History strings with.
    pub fn format(&self) -> super::history::HistoryFormat {
        super::history::HistoryFormat {
            prefix: self.prefix.clone(),
            separator: self.separator.clone(),
            none: self.none.clone(),
        }
    }
}

impl Default for HistoryDef {
    fn default() -> Self {
        HistoryDef {
            delay: None,
            delays: BTreeMap::new(),
            prefix: d_prefix(),
            separator: d_sep(),
            none: d_none(),
        }
    }
}

#[derive(Debug, Clone, Copy, Default, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum WriteOrder {
    /// windows are written in `emit` order; a later write wins overlaps
    #[default]
    Declared,
    /// stably sorted by trigger frame first
    ByTrigger,
}

#[derive(Debug, Clone, Copy, Default, Deserialize, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum MissingPolicy {
    /// the episode is an error
    Fail,
    /// the episode is left out of the labeled output
    Skip,
    /// the episode is labeled with what was found, with a warning
    #[default]
    Warn,
}

/// One entry of `emit` / `expected_order`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EmitDef {
    #[serde(default)]
    pub event: Option<String>,
    #[serde(default)]
    pub at: Option<String>,
    #[serde(default)]
    pub optional: bool,
    #[serde(default)]
    pub interleave: Option<Vec<EmitDef>>,
    /// emit only where every test holds at the trigger frame
    #[serde(default)]
    pub when: Vec<Test>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProfileDef {
    #[serde(default)]
    pub description: Option<String>,
    #[serde(default)]
    pub params: BTreeMap<String, Param>,
    #[serde(default)]
    pub windows: BTreeMap<String, WindowDef>,
    #[serde(default)]
    pub history: Option<ProfileHistory>,
}

/// What a profile may change in `history`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProfileHistory {
    #[serde(default)]
    pub delay: Option<ExprSrc>,
    #[serde(default)]
    pub delays: BTreeMap<String, ExprSrc>,
}

fn d_fail() -> MissingPolicy {
    MissingPolicy::Fail
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskFile {
    pub task: String,
    #[serde(default)]
    pub description: Option<String>,
    #[serde(default)]
    pub reference: Option<String>,
    /// signal name → unit the rules assume
    pub signals: BTreeMap<String, String>,
    #[serde(default)]
    pub params: BTreeMap<String, Param>,
    pub events: Vec<EventDef>,
    /// each step is a single-key mapping `{primitive: {params}}`
    #[serde(with = "serde_norway::with::singleton_map_recursive")]
    pub steps: BTreeMap<String, StepDef>,
    pub emit: Vec<EmitDef>,
    /// the order events must come in (default: the `emit` order; `[]` checks nothing)
    #[serde(default)]
    pub expected_order: Option<Vec<EmitDef>>,
    #[serde(default)]
    pub windows: BTreeMap<String, WindowDef>,
    #[serde(default)]
    pub history: HistoryDef,
    #[serde(default)]
    pub write_order: WriteOrder,
    #[serde(default)]
    pub missing: MissingPolicy,
    /// what a violation of `expected_order` does (default: fail)
    #[serde(default = "d_fail")]
    pub out_of_order: MissingPolicy,
    #[serde(default)]
    pub min_frames: Option<ExprSrc>,
    #[serde(default)]
    pub profiles: BTreeMap<String, ProfileDef>,
}

/// Topologically ordered steps of one scope (the task, or a repeat body).
#[derive(Debug, Clone)]
pub struct Scope {
    pub order: Vec<String>,
    pub kinds: BTreeMap<String, Kind>,
    /// inner scopes of repeat steps
    pub inner: BTreeMap<String, Scope>,
}

/// A validated rule file, ready to evaluate.
#[derive(Debug, Clone)]
pub struct Task {
    pub name: String,
    pub description: Option<String>,
    pub path: PathBuf,
    pub file: TaskFile,
    /// numeric parameters after profile and overrides
    pub numbers: BTreeMap<String, f64>,
    /// event name → definition
    pub events: BTreeMap<String, EventDef>,
    pub scope: Scope,
    /// every expression text, parsed once
    pub exprs: HashMap<String, Ast>,
    /// `emit` with event names templated
    pub emit: Vec<EmitDef>,
    /// `expected_order`, or the order `emit` gives
    pub order: Vec<EmitDef>,
    pub profile: Option<String>,
    text: String,
}

const RESERVED: &[&str] = &["n", "fps", "k", "item", "default"];

impl Task {
    pub fn load(path: &Path) -> Result<Task, RuleError> {
        let text = std::fs::read_to_string(path).map_err(|e| RuleError::io(path, &e))?;
        let t = Task::parse(&text, path)?;
        let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
        // `T.fitted.yaml` (what `--fit` writes) holds task T too
        if t.name != stem && !stem.starts_with(&format!("{}.", t.name)) {
            return Err(t.err(
                &["task"],
                format!(
                    "task `{}` must live in {}.yaml (the file is {stem}.yaml)",
                    t.name, t.name
                ),
            ));
        }
        Ok(t)
    }

    pub fn parse(text: &str, path: &Path) -> Result<Task, RuleError> {
        Task::parse_with(text, path, None, &[])
    }

    /// Parse with a profile and `name=value` parameter overrides applied.
    pub fn parse_with(
        text: &str,
        path: &Path,
        profile: Option<&str>,
        sets: &[(String, String)],
    ) -> Result<Task, RuleError> {
        retired(text, path)?;
        let mut file: TaskFile =
            serde_norway::from_str(text).map_err(|e| yaml_error(path, text, &e))?;
        let err = |keys: &[&str], msg: String| RuleError::at(path, text, keys, msg);
        if let Some(p) = profile {
            let Some(pd) = file.profiles.get(p).cloned() else {
                let known: Vec<_> = file.profiles.keys().cloned().collect();
                return Err(err(
                    &["profiles"],
                    format!(
                        "unknown profile `{p}` (available: {})",
                        if known.is_empty() {
                            "none".into()
                        } else {
                            known.join(", ")
                        }
                    ),
                ));
            };
            for (k, v) in pd.params {
                if !file.params.contains_key(&k) {
                    return Err(err(
                        &["profiles", p, "params", &k],
                        format!("profile sets unknown parameter `{k}`"),
                    ));
                }
                file.params.insert(k, v);
            }
            for (k, v) in pd.windows {
                file.windows.insert(k, v);
            }
            if let Some(h) = pd.history {
                if let Some(d) = h.delay {
                    file.history.delay = Some(d);
                }
                file.history.delays.extend(h.delays);
            }
        }
        for (k, v) in sets {
            let Some(old) = file.params.get(k) else {
                let known: Vec<_> = file.params.keys().cloned().collect();
                return Err(err(
                    &["params"],
                    format!("unknown parameter `{k}` (parameters: {})", known.join(", ")),
                ));
            };
            let new = match old {
                Param::Num(_) | Param::Tunable(_) => {
                    let x: f64 = v.parse().map_err(|_| {
                        err(
                            &["params", k],
                            format!("parameter `{k}` is a number, got `{v}`"),
                        )
                    })?;
                    match old {
                        Param::Tunable(t) => Param::Tunable(TunableParam {
                            value: x,
                            tunable: t.tunable.clone(),
                        }),
                        _ => Param::Num(x),
                    }
                }
                Param::Text(_) => Param::Text(v.clone()),
            };
            file.params.insert(k.clone(), new);
        }
        let mut t = Task {
            name: file.task.clone(),
            description: file.description.clone(),
            path: path.to_path_buf(),
            numbers: BTreeMap::new(),
            events: BTreeMap::new(),
            scope: Scope {
                order: vec![],
                kinds: BTreeMap::new(),
                inner: BTreeMap::new(),
            },
            exprs: HashMap::new(),
            emit: vec![],
            order: vec![],
            profile: profile.map(String::from),
            text: text.to_string(),
            file: file.clone(),
        };
        t.validate(&file)?;
        Ok(t)
    }

    /// The same rule file with another profile / overrides.
    pub fn configure(
        &self,
        profile: Option<&str>,
        sets: &[(String, String)],
    ) -> Result<Task, RuleError> {
        Task::parse_with(&self.text, &self.path, profile, sets)
    }

    fn err(&self, keys: &[&str], msg: String) -> RuleError {
        RuleError::at(&self.path, &self.text, keys, msg)
    }

    fn validate(&mut self, f: &TaskFile) -> Result<(), RuleError> {
        for (name, unit) in &f.signals {
            if !UNITS.contains(&unit.as_str()) && unit != "any" {
                return Err(self.err(
                    &["signals", name],
                    format!("unknown unit `{unit}` (known: any, {})", UNITS.join(", ")),
                ));
            }
        }
        // events
        let mut ids = BTreeSet::new();
        for (i, e) in f.events.iter().enumerate() {
            let is = i.to_string();
            if e.id < 0 {
                return Err(self.err(
                    &["events", &is, "id"],
                    format!("event id {} is negative (-1 is the null label)", e.id),
                ));
            }
            if !ids.insert(e.id) {
                return Err(self.err(
                    &["events", &is, "id"],
                    format!("duplicate event id {}", e.id),
                ));
            }
            if self.events.insert(e.name.clone(), e.clone()).is_some() {
                return Err(self.err(
                    &["events", &is, "name"],
                    format!("duplicate event name `{}`", e.name),
                ));
            }
        }
        for (k, v) in &f.params {
            if RESERVED.contains(&k.as_str())
                || f.signals.contains_key(k)
                || f.steps.contains_key(k)
            {
                return Err(self.err(
                    &["params", k],
                    format!("parameter name `{k}` clashes with a reserved word, signal or step"),
                ));
            }
            if let Param::Tunable(t) = v {
                let r = &t.tunable;
                let bad = if r.min > r.max {
                    Some(format!("tunable range [{}, {}] is empty", r.min, r.max))
                } else if t.value < r.min || t.value > r.max {
                    Some(format!(
                        "value {} is outside its tunable range [{}, {}]",
                        t.value, r.min, r.max
                    ))
                } else if r.step.is_some_and(|st| st <= 0.0 || st.is_nan()) {
                    Some("tunable step must be > 0".to_string())
                } else {
                    None
                };
                if let Some(m) = bad {
                    return Err(self.err(&["params", k], format!("parameter `{k}`: {m}")));
                }
            }
            if let Some(x) = v.number() {
                self.numbers.insert(k.clone(), x);
            }
        }
        for k in f.steps.keys() {
            if RESERVED.contains(&k.as_str()) || f.signals.contains_key(k) {
                return Err(self.err(
                    &["steps", k],
                    format!("step name `{k}` clashes with a reserved word or a signal"),
                ));
            }
        }
        // steps: kinds, references, order
        let outer_kinds: BTreeMap<String, Kind> =
            f.steps.iter().map(|(k, s)| (k.clone(), s.kind())).collect();
        let scope = self.compile_scope(&f.steps, &["steps"], &outer_kinds, None)?;
        self.scope = scope;
        // windows and history
        for (k, w) in &f.windows {
            if k != "default" && !self.events.contains_key(k) {
                return Err(self.err(
                    &["windows", k],
                    format!(
                        "window for unknown event `{k}` (events: {})",
                        self.event_names()
                    ),
                ));
            }
            self.check_static(&w.back, &["windows", k, "back"])?;
            self.check_static(&w.forward, &["windows", k, "forward"])?;
        }
        if let Some(d) = &f.history.delay {
            if d != &ExprSrc::Text("after_window".into()) {
                self.check_static(d, &["history", "delay"])?;
            }
        }
        for (k, d) in &f.history.delays {
            if !self.events.contains_key(k) {
                return Err(self.err(
                    &["history", "delays", k],
                    format!("delay for unknown event `{k}`"),
                ));
            }
            if d != &ExprSrc::Text("after_window".into()) {
                self.check_static(d, &["history", "delays", k])?;
            }
        }
        if let Some(m) = &f.min_frames {
            self.check_static(m, &["min_frames"])?;
        }
        // emit
        if f.emit.is_empty() {
            return Err(self.err(&["emit"], "`emit` lists no events".into()));
        }
        let mut emit = f.emit.clone();
        for (i, e) in emit.iter_mut().enumerate() {
            self.check_emit(e, &["emit".to_string(), i.to_string()], true, &f.params)?;
        }
        let mut eo = match &f.expected_order {
            Some(eo) => eo.clone(),
            None => order_of(&emit),
        };
        self.emit = emit;
        for (i, e) in eo.iter_mut().enumerate() {
            self.check_emit(
                e,
                &["expected_order".to_string(), i.to_string()],
                false,
                &f.params,
            )?;
        }
        self.order = eo;
        Ok(())
    }

    /// An emit's `when` tests: known signals or series, bounds from parameters and steps.
    fn check_when(&mut self, ts: &[Test], k: &[&str]) -> Result<(), RuleError> {
        let mut kw = k.to_vec();
        kw.push("when");
        for (i, t) in ts.iter().enumerate() {
            let is = i.to_string();
            let mut ki = kw.clone();
            ki.push(&is);
            t.check("", TestUse::Frame)
                .map_err(|(_, m)| self.err(&ki, m))?;
            let known = self.file.signals.contains_key(&t.signal)
                || self.scope.kinds.get(&t.signal) == Some(&Kind::Series);
            if !known {
                let mut ks = ki.clone();
                ks.push("signal");
                return Err(self.err(
                    &ks,
                    format!(
                        "unknown signal `{}` (a task signal or a series step)",
                        t.signal
                    ),
                ));
            }
            let mut r = super::primitives::Refs::default();
            t.refs("", &mut r);
            for (_, e) in r.exprs {
                let ast = self.parse_expr(e, &ki)?;
                let mut d = Vec::new();
                let kinds = self.scope.kinds.clone();
                self.check_names(
                    &ast,
                    &ki,
                    &kinds,
                    &BTreeMap::new(),
                    &BTreeSet::new(),
                    false,
                    false,
                    &mut d,
                )?;
            }
        }
        Ok(())
    }

    fn event_names(&self) -> String {
        self.events.keys().cloned().collect::<Vec<_>>().join(", ")
    }

    /// Expressions that may use only parameters, `n` and `fps`.
    fn check_static(&mut self, e: &ExprSrc, keys: &[&str]) -> Result<(), RuleError> {
        let ast = self.parse_expr(e, keys)?;
        let mut names = Vec::new();
        expr::names(&ast, &mut names);
        for n in names {
            if self.file.params.contains_key(&n) && !self.numbers.contains_key(&n) {
                return Err(self.err(keys, format!("parameter `{n}` is text, not a number")));
            }
            if !(n == "n" || n == "fps" || self.numbers.contains_key(&n)) {
                return Err(self.err(
                    keys,
                    format!(
                        "`{n}` is not a parameter (here only parameters, n and fps may be used)"
                    ),
                ));
            }
        }
        Ok(())
    }

    fn parse_expr(&mut self, e: &ExprSrc, keys: &[&str]) -> Result<Ast, RuleError> {
        let t = e.text();
        if let Some(a) = self.exprs.get(&t) {
            return Ok(a.clone());
        }
        let a =
            expr::parse(&t).map_err(|m| self.err(keys, format!("bad expression `{t}`: {m}")))?;
        self.exprs.insert(t, a.clone());
        Ok(a)
    }

    fn check_emit(
        &mut self,
        e: &mut EmitDef,
        keys: &[String],
        need_event: bool,
        params: &BTreeMap<String, Param>,
    ) -> Result<(), RuleError> {
        let k: Vec<&str> = keys.iter().map(|s| s.as_str()).collect();
        if !e.when.is_empty() {
            if !need_event {
                let mut kw = k.clone();
                kw.push("when");
                return Err(self.err(&kw, "`when` belongs to `emit` entries only".into()));
            }
            self.check_when(&e.when.clone(), &k)?;
        }
        if let Some(items) = &mut e.interleave {
            if e.event.is_some() || e.at.is_some() {
                return Err(self.err(
                    &k,
                    "an entry has either `interleave` or `event`/`at`, not both".into(),
                ));
            }
            for (i, it) in items.iter_mut().enumerate() {
                let mut kk = keys.to_vec();
                kk.push("interleave".into());
                kk.push(i.to_string());
                self.check_emit(it, &kk, need_event, params)?;
            }
            return Ok(());
        }
        let Some(at) = &e.at else {
            return Err(self.err(&k, "entry needs `at` (a step)".into()));
        };
        let mut ka = k.clone();
        ka.push("at");
        match self.kind_of_ref(at) {
            Some(Kind::Frame | Kind::Frames | Kind::OptFrames) => {}
            Some(kd) => {
                return Err(self.err(
                    &ka,
                    format!("`{at}` is a {kd:?} step, not a frame or list of frames"),
                ))
            }
            None => {
                return Err(self.err(
                    &ka,
                    format!(
                        "unknown step `{at}` (steps: {})",
                        self.all_steps().join(", ")
                    ),
                ))
            }
        }
        if need_event {
            let Some(ev) = &e.event else {
                return Err(self.err(&k, "entry needs `event`".into()));
            };
            let name = template(ev, params).map_err(|m| self.err(&k, m))?;
            if !self.events.contains_key(&name) {
                let mut ke = k.clone();
                ke.push("event");
                return Err(self.err(
                    &ke,
                    format!("unknown event `{name}` (events: {})", self.event_names()),
                ));
            }
            e.event = Some(name);
        }
        Ok(())
    }

    fn all_steps(&self) -> Vec<String> {
        let mut v: Vec<String> = self.scope.order.clone();
        for (r, s) in &self.scope.inner {
            for n in &s.order {
                v.push(format!("{r}.{n}"));
            }
        }
        v
    }

    /// Kind of an outer reference (`grab`, `closes`, `cycles.scoop`).
    pub fn kind_of_ref(&self, r: &str) -> Option<Kind> {
        if let Some(k) = self.scope.kinds.get(r) {
            return Some(*k);
        }
        let (a, b) = r.split_once('.')?;
        let inner = self.scope.inner.get(a)?;
        match inner.kinds.get(b)? {
            Kind::Frame => Some(Kind::OptFrames),
            Kind::Scalar => Some(Kind::OptFrames),
            _ => None,
        }
    }

    fn compile_scope(
        &mut self,
        steps: &BTreeMap<String, StepDef>,
        at: &[&str],
        outer: &BTreeMap<String, Kind>,
        repeat: Option<(&StepDef, &BTreeMap<String, Kind>)>,
    ) -> Result<Scope, RuleError> {
        let kinds: BTreeMap<String, Kind> =
            steps.iter().map(|(k, s)| (k.clone(), s.kind())).collect();
        let signals: BTreeSet<String> = self.file.signals.keys().cloned().collect();
        let mut deps: BTreeMap<String, Vec<String>> = BTreeMap::new();
        let mut inner_scopes = BTreeMap::new();
        let (carry, has_item) = match repeat {
            Some((StepDef::Repeat(r), _)) => (
                r.carry.keys().cloned().collect::<BTreeSet<_>>(),
                r.over.is_some(),
            ),
            _ => (BTreeSet::new(), false),
        };
        for (name, step) in steps {
            let mut base: Vec<&str> = at.to_vec();
            base.push(name);
            base.push(step.primitive());
            let refs = step.refs();
            let (exprs, sigs, lists) = (refs.exprs, refs.signals, refs.lists);
            let mut d = Vec::new();
            let keypath = |k: &str| -> Vec<String> {
                let mut v: Vec<String> = base.iter().map(|s| s.to_string()).collect();
                v.extend(k.split('.').filter(|s| !s.is_empty()).map(String::from));
                v
            };
            for (k, sname) in &sigs {
                let kp = keypath(k);
                let kr: Vec<&str> = kp.iter().map(|s| s.as_str()).collect();
                if signals.contains(*sname) {
                    continue;
                }
                let kd = kinds.get(*sname).or(outer.get(*sname));
                match kd {
                    Some(Kind::Series) => {
                        if kinds.contains_key(*sname) {
                            d.push(sname.to_string());
                        }
                    }
                    Some(other) => {
                        return Err(self.err(
                            &kr,
                            format!("`{sname}` is a {other:?} step, not a signal or series"),
                        ))
                    }
                    None => {
                        let mut known: Vec<String> = signals.iter().cloned().collect();
                        known.extend(
                            kinds
                                .iter()
                                .chain(outer.iter())
                                .filter(|(_, k)| **k == Kind::Series)
                                .map(|(n, _)| n.clone()),
                        );
                        known.sort();
                        known.dedup();
                        return Err(self.err(
                            &kr,
                            format!(
                                "unknown signal `{sname}` (signals and series: {})",
                                known.join(", ")
                            ),
                        ));
                    }
                }
            }
            for (k, lname) in &lists {
                let kp = keypath(k);
                let kr: Vec<&str> = kp.iter().map(|s| s.as_str()).collect();
                let kd = kinds
                    .get(*lname)
                    .copied()
                    .or_else(|| outer.get(*lname).copied())
                    .or_else(|| self.kind_of_ref(lname));
                let want_groups = *k == "over";
                match kd {
                    Some(Kind::Groups) if want_groups => {}
                    Some(Kind::Frames | Kind::OptFrames) if !want_groups => {}
                    Some(other) => {
                        return Err(self.err(
                            &kr,
                            format!(
                                "`{lname}` is a {other:?} step; expected {}",
                                if want_groups {
                                    "groups (mask_groups)"
                                } else {
                                    "a list of frames"
                                }
                            ),
                        ))
                    }
                    None => return Err(self.err(&kr, format!("unknown step `{lname}`"))),
                }
                if kinds.contains_key(*lname) {
                    d.push(lname.to_string());
                }
            }
            for (k, e) in &exprs {
                let kp = keypath(k);
                let kr: Vec<&str> = kp.iter().map(|s| s.as_str()).collect();
                let ast = self.parse_expr(e, &kr)?;
                self.check_names(
                    &ast,
                    &kr,
                    &kinds,
                    outer,
                    &carry,
                    has_item,
                    repeat.is_some(),
                    &mut d,
                )?;
            }
            if let StepDef::Repeat(rep) = step {
                let (over, inner, cdefs) = (&rep.over, &rep.steps, &rep.carry);
                if repeat.is_some() {
                    return Err(
                        self.err(&base, "a repeat cannot be nested in another repeat".into())
                    );
                }
                self.check_params(step, &base)?;
                for (cn, _) in cdefs.iter() {
                    if inner.contains_key(cn) || RESERVED.contains(&cn.as_str()) {
                        return Err(self.err(
                            &base,
                            format!("carry `{cn}` clashes with a step or reserved word"),
                        ));
                    }
                }
                let mut merged = outer.clone();
                merged.extend(kinds.iter().map(|(a, b)| (a.clone(), *b)));
                let mut ib = base.clone();
                ib.push("steps");
                let sc = self.compile_scope(inner, &ib, &merged, Some((step, &kinds)))?;
                // carry expressions: init sees the outer scope, next sees the inner scope
                let carry_names: BTreeSet<String> = cdefs.keys().cloned().collect();
                for (cn, cd) in cdefs {
                    let mut kp = base.clone();
                    kp.extend(["carry", cn.as_str(), "init"]);
                    let ast = self.parse_expr(&cd.init, &kp)?;
                    self.check_names(
                        &ast,
                        &kp,
                        &kinds,
                        outer,
                        &BTreeSet::new(),
                        false,
                        false,
                        &mut d,
                    )?;
                    kp.pop();
                    kp.push("next");
                    let ast = self.parse_expr(&cd.next, &kp)?;
                    let mut dd = Vec::new();
                    let ik: BTreeMap<String, Kind> =
                        inner.iter().map(|(a, b)| (a.clone(), b.kind())).collect();
                    self.check_names(
                        &ast,
                        &kp,
                        &ik,
                        &merged,
                        &carry_names,
                        over.is_some(),
                        true,
                        &mut dd,
                    )?;
                }
                // inner steps may read outer steps: the repeat depends on them
                for s in inner.values() {
                    let r = s.refs();
                    let (es, ss, ls) = (r.exprs, r.signals, r.lists);
                    for (_, e) in es {
                        let mut ns = Vec::new();
                        expr::names(&self.exprs[&e.text()], &mut ns);
                        for nm in ns {
                            let b = nm.split('.').next().unwrap_or("").to_string();
                            if kinds.contains_key(&b) && b != *name {
                                d.push(b);
                            }
                        }
                    }
                    for (_, x) in ss.into_iter().chain(ls) {
                        let b = x.split('.').next().unwrap_or("").to_string();
                        if kinds.contains_key(&b) && !inner.contains_key(x) {
                            d.push(b);
                        }
                    }
                }
                for (cn, cd) in cdefs {
                    let _ = cn;
                    let mut ns = Vec::new();
                    expr::names(&self.exprs[&cd.init.text()], &mut ns);
                    d.extend(ns.into_iter().filter(|x| kinds.contains_key(x)));
                }
                inner_scopes.insert(name.clone(), sc);
            } else {
                self.check_params(step, &base)?;
            }
            d.sort();
            d.dedup();
            deps.insert(name.clone(), d);
        }
        // topological order, deterministic (by name among ready steps)
        let mut order = Vec::new();
        let mut state: BTreeMap<String, u8> = BTreeMap::new();
        fn visit(
            n: &str,
            deps: &BTreeMap<String, Vec<String>>,
            state: &mut BTreeMap<String, u8>,
            order: &mut Vec<String>,
            stack: &mut Vec<String>,
        ) -> Result<(), Vec<String>> {
            match state.get(n) {
                Some(2) => return Ok(()),
                Some(1) => {
                    let i = stack.iter().position(|s| s == n).unwrap_or(0);
                    let mut cyc = stack[i..].to_vec();
                    cyc.push(n.to_string());
                    return Err(cyc);
                }
                _ => {}
            }
            state.insert(n.to_string(), 1);
            stack.push(n.to_string());
            for d in deps.get(n).map(|v| v.as_slice()).unwrap_or(&[]) {
                visit(d, deps, state, order, stack)?;
            }
            stack.pop();
            state.insert(n.to_string(), 2);
            order.push(n.to_string());
            Ok(())
        }
        for n in steps.keys() {
            let mut stack = Vec::new();
            if let Err(cyc) = visit(n, &deps, &mut state, &mut order, &mut stack) {
                let mut kp = at.to_vec();
                kp.push(&cyc[0]);
                return Err(self.err(
                    &kp,
                    format!("cycle in step references: {}", cyc.join(" -> ")),
                ));
            }
        }
        Ok(Scope {
            order,
            kinds,
            inner: inner_scopes,
        })
    }

    #[allow(clippy::too_many_arguments)]
    fn check_names(
        &self,
        ast: &Ast,
        kr: &[&str],
        kinds: &BTreeMap<String, Kind>,
        outer: &BTreeMap<String, Kind>,
        carry: &BTreeSet<String>,
        has_item: bool,
        in_repeat: bool,
        d: &mut Vec<String>,
    ) -> Result<(), RuleError> {
        let mut uses: Vec<(String, bool)> = Vec::new();
        collect_uses(ast, false, &mut uses);
        for (nm, as_list) in uses {
            let scalar_ok = nm == "n"
                || nm == "fps"
                || self.numbers.contains_key(&nm)
                || carry.contains(&nm)
                || (in_repeat && nm == "k")
                || (has_item && (nm == "item.start" || nm == "item.end"));
            if scalar_ok {
                if as_list {
                    return Err(self.err(kr, format!("`{nm}` is a number, not a list")));
                }
                continue;
            }
            if self.file.params.contains_key(&nm) {
                return Err(self.err(
                    kr,
                    format!("parameter `{nm}` is text and cannot be used in an expression"),
                ));
            }
            let kd = kinds
                .get(&nm)
                .copied()
                .or_else(|| outer.get(&nm).copied())
                .or_else(|| self.kind_of_ref(&nm))
                .or_else(|| {
                    // a sibling repeat's outputs while compiling the outer scope
                    let (a, b) = nm.split_once('.')?;
                    match kinds.get(a) {
                        Some(Kind::Repeat) => {
                            if let StepDef::Repeat(r) = self.file.steps.get(a)? {
                                matches!(r.steps.get(b)?.kind(), Kind::Frame | Kind::Scalar)
                                    .then_some(Kind::OptFrames)
                            } else {
                                None
                            }
                        }
                        _ => None,
                    }
                });
            match (kd, as_list) {
                (Some(Kind::Frame | Kind::Scalar), false) => {}
                (Some(Kind::Frames | Kind::OptFrames), true) => {}
                (Some(k), true) => {
                    return Err(
                        self.err(kr, format!("`{nm}` is a {k:?} step, not a list of frames"))
                    )
                }
                (Some(k), false) => {
                    let m = if matches!(k, Kind::Frames | Kind::OptFrames) {
                        format!("`{nm}` is a list of frames; use it with [index], first(), last() or len()")
                    } else {
                        format!("`{nm}` is a {k:?} step and has no single value")
                    };
                    return Err(self.err(kr, m));
                }
                (None, _) => {
                    let hint = if nm.starts_with("item.") {
                        " (`item` exists only inside a repeat with `over`)"
                    } else if nm == "k" {
                        " (`k` exists only inside a repeat)"
                    } else {
                        ""
                    };
                    return Err(self.err(kr, format!("unknown name `{nm}`{hint}")));
                }
            }
            let b = nm.split('.').next().unwrap_or("").to_string();
            if kinds.contains_key(&nm) {
                d.push(nm.clone());
            } else if kinds.get(&b) == Some(&Kind::Repeat) {
                d.push(b);
            }
        }
        Ok(())
    }

    /// The primitive's own checks, located at the key they name.
    fn check_params(&self, step: &StepDef, base: &[&str]) -> Result<(), RuleError> {
        let res = match step {
            StepDef::Repeat(r) => r.check(),
            _ => step.as_primitive().map_or(Ok(()), |p| p.check()),
        };
        res.map_err(|(key, msg)| {
            let mut kp: Vec<&str> = base.to_vec();
            kp.extend(key.split('.').filter(|s| !s.is_empty()));
            self.err(&kp, msg)
        })
    }

    /// A short human-readable description (for `--check`).
    pub fn describe(&self) -> String {
        let mut s = format!(
            "task {} ({}): {} event(s), {} step(s)\n",
            self.name,
            self.path.display(),
            self.events.len(),
            self.scope.order.len()
        );
        let mut evs: Vec<&EventDef> = self.events.values().collect();
        evs.sort_by_key(|e| e.id);
        for e in evs {
            s.push_str(&format!("  {:>3} {:<14} \"{}\"\n", e.id, e.name, e.phrase));
        }
        s.push_str(&format!(
            "  signals: {}\n",
            self.file
                .signals
                .iter()
                .map(|(k, v)| format!("{k} [{v}]"))
                .collect::<Vec<_>>()
                .join(", ")
        ));
        s.push_str(&format!(
            "  steps in evaluation order: {}\n",
            self.scope.order.join(", ")
        ));
        if let Some(p) = &self.profile {
            s.push_str(&format!("  profile: {p}\n"));
        }
        if !self.file.profiles.is_empty() {
            s.push_str(&format!(
                "  profiles: {}\n",
                self.file
                    .profiles
                    .keys()
                    .cloned()
                    .collect::<Vec<_>>()
                    .join(", ")
            ));
        }
        s
    }

    /// Signals the task reads (for the reader's column projection).
    pub fn signal_names(&self) -> BTreeSet<String> {
        self.file.signals.keys().cloned().collect()
    }

    /// Check that a labeler provides every signal in the unit the rules assume.
    pub fn check_labeler(&self, lab: &Labeler) -> Result<(), RuleError> {
        for (name, unit) in &self.file.signals {
            match lab.signals.get(name) {
                None => {
                    return Err(self.err(
                        &["signals", name],
                        format!(
                            "labeler `{}` ({}) has no signal `{name}` (it has: {})",
                            lab.name,
                            lab.path.display(),
                            lab.signals.keys().cloned().collect::<Vec<_>>().join(", ")
                        ),
                    ))
                }
                Some(s) if unit != "any" && &s.unit != unit => {
                    return Err(self.err(
                        &["signals", name],
                        format!(
                            "task expects `{name}` in {unit}, labeler `{}` gives {}",
                            lab.name, s.unit
                        ),
                    ));
                }
                _ => {}
            }
        }
        Ok(())
    }
}

/// The default `expected_order`: the `emit` entries' steps in order, one entry for a run of
/// emits at the same step (a `when` pair).
fn order_of(emit: &[EmitDef]) -> Vec<EmitDef> {
    let mut out: Vec<EmitDef> = Vec::new();
    for e in emit {
        let o = EmitDef {
            event: None,
            at: e.at.clone(),
            optional: false,
            interleave: e.interleave.as_ref().map(|v| order_of(v)),
            when: Vec::new(),
        };
        let same = matches!(out.last(), Some(l) if l.interleave.is_none() && o.interleave.is_none() && l.at == o.at);
        if !same {
            out.push(o);
        }
    }
    out
}

/// Called per step with its key path, primitive name and parameters.
type StepCheck<'c> = dyn FnMut(&[String], &str, &serde_norway::Value) -> Result<(), RuleError> + 'c;

/// Retired primitives and keys, found before the file is deserialised so the error names
/// the replacement rather than "unknown variant".
fn retired(text: &str, path: &Path) -> Result<(), RuleError> {
    let Ok(doc) = serde_norway::from_str::<serde_norway::Value>(text) else {
        return Ok(()); // the typed parse reports syntax errors with their position
    };
    let err = |keys: &[&str], m: &str| Err(RuleError::at(path, text, keys, m.to_string()));
    fn key_names(v: &serde_norway::Value) -> Vec<String> {
        v.as_mapping()
            .map(|m| {
                m.keys()
                    .filter_map(|k| k.as_str().map(String::from))
                    .collect()
            })
            .unwrap_or_default()
    }
    fn scan(
        steps: &serde_norway::Value,
        at: &[String],
        check: &mut StepCheck<'_>,
    ) -> Result<(), RuleError> {
        let Some(m) = steps.as_mapping() else {
            return Ok(());
        };
        for (name, body) in m {
            let (Some(name), Some(b)) = (name.as_str(), body.as_mapping()) else {
                continue;
            };
            for (prim, params) in b {
                let Some(prim) = prim.as_str() else { continue };
                let mut kp = at.to_vec();
                kp.extend([name.to_string(), prim.to_string()]);
                check(&kp, prim, params)?;
                if prim == "repeat" {
                    if let Some(inner) = params.get("steps") {
                        let mut ki = kp.clone();
                        ki.push("steps".into());
                        scan(inner, &ki, check)?;
                    }
                }
            }
        }
        Ok(())
    }
    let mut check = |kp: &[String], prim: &str, params: &serde_norway::Value| {
        let k: Vec<&str> = kp.iter().map(|s| s.as_str()).collect();
        if let Some((_, m)) = RETIRED.iter().find(|(r, _)| *r == prim) {
            return err(&k, m);
        }
        for key in key_names(params) {
            if let Some((_, _, m)) = RETIRED_KEYS
                .iter()
                .find(|(p, kk, _)| *p == prim && *kk == key)
            {
                let mut kk = k.clone();
                kk.push(&key);
                return err(&kk, m);
            }
        }
        Ok(())
    };
    if let Some(steps) = doc.get("steps") {
        scan(steps, &["steps".to_string()], &mut check)?;
    }
    if let Some(p) = doc.get("profiles").and_then(|p| p.as_mapping()) {
        for (name, body) in p {
            let Some(name) = name.as_str() else { continue };
            if body.get("history_delay").is_some() {
                return err(
                    &["profiles", name, "history_delay"],
                    "`history_delay` in a profile was removed: use `history: {delay: ...}`",
                );
            }
        }
    }
    Ok(())
}

/// Names used by an expression, and whether each is used as a list.
fn collect_uses(a: &Ast, list_ctx: bool, out: &mut Vec<(String, bool)>) {
    match a {
        Ast::Num(_) => {}
        Ast::Name(n) => out.push((n.clone(), list_ctx)),
        Ast::Index(n, i) => {
            out.push((n.clone(), true));
            collect_uses(i, false, out);
        }
        Ast::Call(f, args) => {
            let l = expr::takes_list(f);
            for x in args {
                collect_uses(x, l, out);
            }
        }
        Ast::Bin(_, l, r) => {
            collect_uses(l, false, out);
            collect_uses(r, false, out);
        }
        Ast::Neg(x) => collect_uses(x, false, out),
    }
}

/// Fill `{param}` placeholders in an event name.
pub fn template(s: &str, params: &BTreeMap<String, Param>) -> Result<String, String> {
    let mut out = String::new();
    let mut rest = s;
    while let Some(i) = rest.find('{') {
        out.push_str(&rest[..i]);
        let j = rest[i..]
            .find('}')
            .ok_or_else(|| format!("unclosed `{{` in `{s}`"))?
            + i;
        let key = &rest[i + 1..j];
        match params.get(key) {
            Some(Param::Text(v)) => out.push_str(v),
            Some(p @ (Param::Num(_) | Param::Tunable(_))) => {
                out.push_str(&p.number().unwrap_or_default().to_string())
            }
            None => return Err(format!("`{{{key}}}` in `{s}` is not a parameter")),
        }
        rest = &rest[j + 1..];
    }
    out.push_str(rest);
    Ok(out)
}
