//! Evaluates a [`Task`] on one episode's [`Signals`]: triggers, windows, labels, history,
//! warnings and per-step diagnostics. Pure and `Send`: no I/O, no shared state.

use std::collections::BTreeMap;

use serde::Serialize;

use super::expr;
use super::history::{self, History};
use super::primitives::{test::all_at, Cx, Inputs, Kind, StepDef, Stop, Val};
use super::rules::{EmitDef, ExprSrc, MissingPolicy, Task, WriteOrder};
use super::signals::Signals;
use super::LabelError;

/// One detected event occurrence.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Event {
    pub event: String,
    pub id: i64,
    pub phrase: String,
    /// 0-based occurrence of this event name in the episode (repeated events count up)
    pub occurrence: usize,
    pub trigger: usize,
    /// inclusive `[start, end]`, clamped to the episode; `None` if the clamp left nothing
    pub window: Option<[usize; 2]>,
    /// first frame whose history shows the phrase (may be past the episode end)
    pub history_from: i64,
}

/// What the missing-event policy did.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    Complete,
    /// labeled with what was found (`missing: warn`)
    Warned,
    /// left out of the labeled output (`missing: skip`)
    Skipped,
}

/// Intermediate quantities per step, for the verify viewer.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Diagnostics {
    pub series: BTreeMap<String, Vec<f64>>,
    pub frames: BTreeMap<String, Option<usize>>,
    pub lists: BTreeMap<String, Vec<usize>>,
    pub groups: BTreeMap<String, Vec<[usize; 2]>>,
    pub values: BTreeMap<String, Option<f64>>,
}

/// Result for one episode.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeLabels {
    pub episode_index: i64,
    pub len: usize,
    /// found events, in window-write order
    pub events: Vec<Event>,
    /// required occurrences that were not found, e.g. `scoop#2`
    pub missing: Vec<String>,
    pub outcome: Outcome,
    /// per frame, -1 = null
    pub labels: Vec<i64>,
    pub history: History,
    pub warnings: Vec<String>,
    pub diagnostics: Option<Diagnostics>,
}

#[derive(Debug, Clone, Default)]
pub struct LabelOptions {
    pub diagnostics: bool,
}

struct Env<'a> {
    task: &'a Task,
    sig: &'a Signals,
    n: usize,
    outer: Option<&'a BTreeMap<String, Val>>,
    local: &'a BTreeMap<String, Val>,
    bind: &'a BTreeMap<String, f64>,
}

impl expr::Scope for Env<'_> {
    fn value(&self, name: &str) -> Option<f64> {
        if let Some(v) = self.bind.get(name) {
            return Some(*v);
        }
        if let Some(v) = self.task.numbers.get(name) {
            return Some(*v);
        }
        match name {
            "n" => return Some(self.n as f64),
            "fps" => return Some(self.sig.fps),
            _ => {}
        }
        let v = self
            .local
            .get(name)
            .or_else(|| self.outer.and_then(|o| o.get(name)))?;
        match v {
            Val::Frame(f) => f.map(|x| x as f64),
            Val::Scalar(s) => *s,
            _ => None,
        }
    }
    fn list(&self, name: &str) -> Vec<Option<f64>> {
        let get = |m: &BTreeMap<String, Val>| -> Option<Vec<Option<f64>>> {
            if let Some(Val::Frames(l)) = m.get(name) {
                return Some(l.iter().map(|&x| Some(x as f64)).collect());
            }
            let (a, b) = name.split_once('.')?;
            if let Some(Val::Repeat(m, _)) = m.get(a) {
                return m.get(b).cloned();
            }
            None
        };
        get(self.local)
            .or_else(|| self.outer.and_then(get))
            .unwrap_or_default()
    }
}

impl<'a> Env<'a> {
    fn num(&self, e: &ExprSrc) -> Option<f64> {
        let t = e.text();
        match self.task.exprs.get(&t) {
            Some(a) => expr::eval(a, self),
            // every expression is parsed at load; this only guards hand-edited `Task` values
            None => expr::parse(&t).ok().and_then(|a| expr::eval(&a, self)),
        }
    }
    fn series_of(&self, name: &str) -> Option<&'a [f64]> {
        match self
            .local
            .get(name)
            .or_else(|| self.outer.and_then(|o| o.get(name)))
        {
            Some(Val::Series(s)) => Some(s.as_slice()),
            Some(_) => None,
            None => self.sig.map.get(name).map(|v| v.as_slice()),
        }
    }
}

impl Inputs for Env<'_> {
    fn num(&self, e: &ExprSrc) -> Option<f64> {
        Env::num(self, e)
    }
    fn series(&self, name: &str) -> Option<&[f64]> {
        self.series_of(name)
    }
    fn frames(&self, name: &str) -> Vec<usize> {
        expr::Scope::list(self, name)
            .into_iter()
            .flatten()
            .map(|x| x as usize)
            .collect()
    }
}

struct Run<'t> {
    task: &'t Task,
    sig: &'t Signals,
    n: usize,
    diag: Option<Diagnostics>,
    warnings: Vec<String>,
}

impl<'t> Run<'t> {
    fn fail(&self, step: &str, detail: String) -> LabelError {
        LabelError::Eval {
            episode: self.sig.episode_index,
            task: self.task.name.clone(),
            step: step.to_string(),
            detail,
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn eval_scope(
        &mut self,
        order: &[String],
        steps: &BTreeMap<String, StepDef>,
        inner: &BTreeMap<String, super::rules::Scope>,
        outer: Option<&BTreeMap<String, Val>>,
        bind: &BTreeMap<String, f64>,
        prefix: &str,
        vals: &mut BTreeMap<String, Val>,
    ) -> Result<(), LabelError> {
        for name in order {
            let step = &steps[name];
            let full = if prefix.is_empty() {
                name.clone()
            } else {
                format!("{prefix}{name}")
            };
            let v = {
                let env = Env {
                    task: self.task,
                    sig: self.sig,
                    n: self.n,
                    outer,
                    local: vals,
                    bind,
                };
                if let StepDef::Repeat(_) = step {
                    None
                } else {
                    Some(self.eval_step(&env, &full, step)?)
                }
            };
            let v = match v {
                Some(v) => v,
                None => self.eval_repeat(name, step, &inner[name], vals, bind)?,
            };
            if let Some(d) = self.diag.as_mut() {
                match &v {
                    Val::Series(s) => {
                        d.series.insert(full.clone(), s.clone());
                    }
                    Val::Frame(f) => {
                        d.frames.insert(full.clone(), *f);
                    }
                    Val::Scalar(s) => {
                        d.values.insert(full.clone(), *s);
                    }
                    Val::Frames(l) => {
                        d.lists.insert(full.clone(), l.clone());
                    }
                    Val::Groups(g) => {
                        d.groups
                            .insert(full.clone(), g.iter().map(|&(a, b)| [a, b]).collect());
                    }
                    Val::Repeat(..) | Val::Absent => {}
                }
            }
            vals.insert(name.clone(), v);
        }
        Ok(())
    }

    fn eval_repeat(
        &mut self,
        name: &str,
        step: &StepDef,
        scope: &super::rules::Scope,
        outer_vals: &BTreeMap<String, Val>,
        outer_bind: &BTreeMap<String, f64>,
    ) -> Result<Val, LabelError> {
        let StepDef::Repeat(rep) = step else {
            unreachable!("eval_repeat runs repeat steps only")
        };
        let (carry, steps) = (&rep.carry, &rep.steps);
        let (count, groups) = {
            let env = Env {
                task: self.task,
                sig: self.sig,
                n: self.n,
                outer: None,
                local: outer_vals,
                bind: outer_bind,
            };
            let count = rep
                .count
                .as_ref()
                .map(|c| env.num(c).map(|v| v.max(0.0) as usize).unwrap_or(0));
            let groups = match &rep.over {
                Some(o) => match outer_vals.get(o) {
                    Some(Val::Groups(g)) => Some(g.clone()),
                    _ => Some(Vec::new()),
                },
                None => None,
            };
            (count, groups)
        };
        let (iters, need) = rep.plan(count, groups.as_ref().map(|g| g.len()));
        // a carry whose value is not found is simply unbound: expressions using it are not found
        let mut carried: BTreeMap<String, f64> = BTreeMap::new();
        {
            let env = Env {
                task: self.task,
                sig: self.sig,
                n: self.n,
                outer: None,
                local: outer_vals,
                bind: outer_bind,
            };
            for (cn, cd) in carry {
                if let Some(v) = env.num(&cd.init) {
                    carried.insert(cn.clone(), v);
                }
            }
        }
        let outputs: Vec<String> = scope
            .order
            .iter()
            .filter(|s| matches!(scope.kinds[*s], Kind::Frame | Kind::Scalar))
            .cloned()
            .collect();
        let mut lists: BTreeMap<String, Vec<Option<f64>>> =
            outputs.iter().map(|o| (o.clone(), Vec::new())).collect();
        for k in 0..iters {
            let mut bind = outer_bind.clone();
            bind.insert("k".into(), k as f64);
            if let Some(g) = &groups {
                bind.insert("item.start".into(), g[k].0 as f64);
                bind.insert("item.end".into(), g[k].1 as f64);
            }
            for (c, v) in &carried {
                bind.insert(c.clone(), *v);
            }
            let mut local = BTreeMap::new();
            self.eval_scope(
                &scope.order,
                steps,
                &BTreeMap::new(),
                Some(outer_vals),
                &bind,
                &format!("{name}[{k}]."),
                &mut local,
            )?;
            let env = Env {
                task: self.task,
                sig: self.sig,
                n: self.n,
                outer: Some(outer_vals),
                local: &local,
                bind: &bind,
            };
            for o in &outputs {
                lists.get_mut(o).unwrap().push(expr::Scope::value(&env, o));
            }
            for (cn, cd) in carry {
                match env.num(&cd.next) {
                    Some(v) => {
                        carried.insert(cn.clone(), v);
                    }
                    None => {
                        carried.remove(cn);
                    }
                }
            }
        }
        for l in lists.values_mut() {
            while l.len() < need {
                l.push(None);
            }
        }
        if let Some(d) = self.diag.as_mut() {
            for (o, l) in &lists {
                d.lists.insert(
                    format!("{name}.{o}"),
                    l.iter().flatten().map(|&x| x as usize).collect(),
                );
            }
        }
        Ok(Val::Repeat(lists, need))
    }

    fn absent(&mut self, step: &str, signal: &str) -> Val {
        let w = format!(
            "episode {}: step `{step}` reads signal `{signal}`, which this episode does not have",
            self.sig.episode_index
        );
        if !self.warnings.contains(&w) {
            self.warnings.push(w);
        }
        Val::Absent
    }

    fn eval_step(&mut self, env: &Env<'_>, name: &str, step: &StepDef) -> Result<Val, LabelError> {
        let prim = step
            .as_primitive()
            .expect("repeat steps are run by eval_repeat");
        let kind = prim.kind();
        let mut extra = BTreeMap::new();
        let diag_on = self.diag.is_some();
        let res = {
            let mut cx = Cx {
                inputs: env,
                n: self.n,
                step: name,
                episode: self.sig.episode_index,
                task: &self.task.name,
                warnings: &mut self.warnings,
                diag: diag_on.then_some(&mut extra),
            };
            prim.eval(&mut cx)
        };
        if let Some(d) = self.diag.as_mut() {
            d.series.extend(extra);
        }
        match res {
            Ok(v) => Ok(v),
            Err(Stop::NotFound) => Ok(Val::none_of(kind)),
            Err(Stop::Absent(signals)) => {
                for s in &signals {
                    self.absent(name, s);
                }
                Ok(match kind {
                    Kind::Series => Val::Absent,
                    k => Val::none_of(k),
                })
            }
            Err(Stop::Fail(detail)) => Err(self.fail(name, detail)),
            Err(Stop::TooShort { needed, what }) => Err(LabelError::TooShort {
                episode: self.sig.episode_index,
                len: self.n,
                needed,
                what,
            }),
        }
    }
}

/// One emitted occurrence before windows are applied.
struct Occ {
    event: String,
    trigger: Option<usize>,
    required: bool,
    label: String,
}

/// Whether an emit's `when` holds at a trigger frame.
type Guard<'g> = &'g dyn Fn(&EmitDef, usize) -> bool;

fn flatten(vals: &BTreeMap<String, Val>, e: &EmitDef, keep: Guard<'_>) -> Vec<Occ> {
    let mut occs = flatten_all(vals, e, keep);
    if !e.when.is_empty() {
        occs.retain(|o| o.trigger.is_none_or(|t| keep(e, t)));
    }
    occs
}

fn flatten_all(vals: &BTreeMap<String, Val>, e: &EmitDef, keep: Guard<'_>) -> Vec<Occ> {
    if let Some(items) = &e.interleave {
        let lists: Vec<Vec<Occ>> = items.iter().map(|it| flatten(vals, it, keep)).collect();
        let longest = lists.iter().map(|l| l.len()).max().unwrap_or(0);
        let mut out = Vec::new();
        let mut iters: Vec<std::vec::IntoIter<Occ>> =
            lists.into_iter().map(|l| l.into_iter()).collect();
        for _ in 0..longest {
            for it in iters.iter_mut() {
                if let Some(o) = it.next() {
                    out.push(o);
                }
            }
        }
        return out;
    }
    let at = e.at.as_deref().unwrap_or("");
    let ev_name = e.event.clone().unwrap_or_else(|| at.to_string());
    let one = |t: Option<usize>, req: bool, label: String| Occ {
        event: ev_name.clone(),
        trigger: t,
        required: req,
        label,
    };
    let event = ev_name.clone();
    if let Some(v) = vals.get(at) {
        return match v {
            Val::Frame(f) => vec![one(*f, !e.optional, event.clone())],
            Val::Frames(l) if l.is_empty() => vec![one(None, !e.optional, event.clone())],
            Val::Frames(l) => l
                .iter()
                .enumerate()
                .map(|(i, &f)| one(Some(f), !e.optional, format!("{event}#{i}")))
                .collect(),
            _ => vec![one(None, !e.optional, event.clone())],
        };
    }
    if let Some((a, b)) = at.split_once('.') {
        if let Some(Val::Repeat(m, need)) = vals.get(a) {
            let l = m.get(b).cloned().unwrap_or_default();
            return l
                .iter()
                .enumerate()
                .map(|(i, f)| {
                    one(
                        f.map(|x| x as usize),
                        !e.optional && i < *need,
                        format!("{event}#{i}"),
                    )
                })
                .collect();
        }
    }
    vec![one(None, !e.optional, event)]
}

/// Label one episode. Errors name the episode (and the frame or step where it applies).
pub fn label_signals(
    task: &Task,
    sig: &Signals,
    opts: &LabelOptions,
) -> Result<EpisodeLabels, LabelError> {
    let n = sig.len;
    let ep = sig.episode_index;
    let empty_bind = BTreeMap::new();
    let empty_vals = BTreeMap::new();
    let st = Env {
        task,
        sig,
        n,
        outer: None,
        local: &empty_vals,
        bind: &empty_bind,
    };
    // windows and delays (static expressions)
    let win_of = |ev: &str| -> (i64, i64) {
        let w = task
            .file
            .windows
            .get(ev)
            .or_else(|| task.file.windows.get("default"));
        match w {
            None => (0, 0),
            Some(w) => (
                st.num(&w.back).unwrap_or(0.0) as i64,
                st.num(&w.forward).unwrap_or(0.0) as i64,
            ),
        }
    };
    let min_frames = match &task.file.min_frames {
        Some(e) => st.num(e).unwrap_or(0.0).max(0.0) as usize,
        None => task
            .emit_events()
            .iter()
            .map(|e| {
                let (b, f) = win_of(e);
                (b + f + 1).max(0) as usize
            })
            .max()
            .unwrap_or(0),
    };
    if n < min_frames.max(1) {
        return Err(LabelError::TooShort {
            episode: ep,
            len: n,
            needed: min_frames.max(1),
            what: format!("the longest event window of task {}", task.name),
        });
    }
    let mut run = Run {
        task,
        sig,
        n,
        diag: opts.diagnostics.then(Diagnostics::default),
        warnings: Vec::new(),
    };
    let mut vals = BTreeMap::new();
    run.eval_scope(
        &task.scope.order,
        &task.file.steps,
        &task.scope.inner,
        None,
        &empty_bind,
        "",
        &mut vals,
    )?;
    // occurrences
    let at_end = Env {
        task,
        sig,
        n,
        outer: None,
        local: &vals,
        bind: &empty_bind,
    };
    let guard_warnings = std::cell::RefCell::new(Vec::new());
    let keep = |e: &EmitDef, t: usize| -> bool {
        let mut w = Vec::new();
        let cx = Cx {
            inputs: &at_end,
            n,
            step: e.event.as_deref().unwrap_or(""),
            episode: ep,
            task: &task.name,
            warnings: &mut w,
            diag: None,
        };
        match super::primitives::test::resolve_all(&cx, &e.when) {
            Ok(rs) => all_at(&rs, t),
            Err(_) => {
                guard_warnings.borrow_mut().push(format!(
                    "episode {ep}: the `when` of event `{}` reads a signal this episode does not have; not emitted",
                    e.event.as_deref().unwrap_or("")
                ));
                false
            }
        }
    };
    let mut occs = Vec::new();
    for e in &task.emit {
        occs.extend(flatten(&vals, e, &keep));
    }
    // order check
    let mut seq: Vec<Occ> = Vec::new();
    for e in &task.order {
        seq.extend(flatten(&vals, e, &keep));
    }
    let mut last: Option<(&str, usize)> = None;
    let mut order_error = None;
    for o in &seq {
        if let Some(t) = o.trigger {
            if let Some((pn, pt)) = last {
                if t < pt && order_error.is_none() {
                    order_error = Some(LabelError::OutOfOrder {
                        episode: ep,
                        earlier: pn.to_string(),
                        earlier_frame: pt,
                        later: o.label.clone(),
                        later_frame: t,
                    });
                }
            }
            last = Some((&o.label, t));
        }
    }
    let mut warnings = std::mem::take(&mut run.warnings);
    for w in guard_warnings.into_inner() {
        if !warnings.contains(&w) {
            warnings.push(w);
        }
    }
    let mut order_skip = false;
    if let Some(e) = order_error {
        match task.file.out_of_order {
            MissingPolicy::Fail => return Err(e),
            MissingPolicy::Skip => {
                warnings.push(format!("{e}; skipped"));
                order_skip = true;
            }
            MissingPolicy::Warn => warnings.push(e.to_string()),
        }
    }
    let missing: Vec<String> = occs
        .iter()
        .filter(|o| o.required && o.trigger.is_none())
        .map(|o| o.label.clone())
        .collect();
    let outcome = if order_skip {
        Outcome::Skipped
    } else if missing.is_empty() {
        Outcome::Complete
    } else {
        match task.file.missing {
            MissingPolicy::Fail => {
                return Err(LabelError::MissingEvents {
                    episode: ep,
                    task: task.name.clone(),
                    missing,
                })
            }
            MissingPolicy::Skip => {
                warnings.push(format!(
                    "episode {ep}: skipped, MISSING {}",
                    missing.join(", ")
                ));
                Outcome::Skipped
            }
            MissingPolicy::Warn => {
                warnings.push(format!(
                    "episode {ep}: MISSING {} (labeled with the events found)",
                    missing.join(", ")
                ));
                Outcome::Warned
            }
        }
    };
    let mut found: Vec<&Occ> = occs.iter().filter(|o| o.trigger.is_some()).collect();
    if task.file.write_order == WriteOrder::ByTrigger {
        found.sort_by_key(|o| o.trigger);
    }
    let mut counts: BTreeMap<String, usize> = BTreeMap::new();
    let mut events = Vec::new();
    for o in found {
        let def = &task.events[&o.event];
        let t = o.trigger.unwrap();
        let (back, fwd) = win_of(&o.event);
        let w = history::window(t, back, fwd, n);
        if w.is_none() {
            warnings.push(format!("episode {ep}: event `{}` at frame {t}: its window [t-({back}), t+{fwd}] lies outside the episode ({n} frames)", o.event));
        }
        let delay = match task.file.history.delays.get(&o.event).or(task
            .file
            .history
            .delay
            .as_ref())
        {
            None => fwd + 1,
            Some(ExprSrc::Text(s)) if s == "after_window" => fwd + 1,
            Some(e) => st.num(e).unwrap_or(0.0) as i64,
        };
        let c = counts.entry(o.event.clone()).or_insert(0);
        events.push(Event {
            event: o.event.clone(),
            id: def.id,
            phrase: def.phrase.clone(),
            occurrence: *c,
            trigger: t,
            window: w,
            history_from: t as i64 + delay,
        });
        *c += 1;
    }
    let labels = history::labels(
        n,
        &events.iter().map(|e| (e.id, e.window)).collect::<Vec<_>>(),
    );
    let acts: Vec<(i64, &str)> = events
        .iter()
        .map(|e| (e.history_from, e.phrase.as_str()))
        .collect();
    let history = history::history(n, &acts, &task.file.history.format());
    Ok(EpisodeLabels {
        episode_index: ep,
        len: n,
        events,
        missing,
        outcome,
        labels,
        history,
        warnings,
        diagnostics: run.diag,
    })
}

impl Task {
    /// Event names that `emit` can produce.
    pub fn emit_events(&self) -> Vec<String> {
        fn walk(e: &EmitDef, out: &mut Vec<String>) {
            if let Some(items) = &e.interleave {
                items.iter().for_each(|i| walk(i, out));
            } else if let Some(ev) = &e.event {
                if !out.contains(ev) {
                    out.push(ev.clone());
                }
            }
        }
        let mut out = Vec::new();
        self.emit.iter().for_each(|e| walk(e, &mut out));
        out
    }
}
