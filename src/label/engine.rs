//! Evaluates a [`Task`] on one episode's [`Signals`]: triggers, windows, labels, history,
//! warnings and per-step diagnostics. Pure and `Send`: no I/O, no shared state.

use std::collections::BTreeMap;

use serde::Serialize;

use super::expr;
use super::history::{self, History};
use super::primitives::{crossings, extrema, filters, plateaus, rises, runs, selection, windows};
use super::rules::{Cond, EmitDef, ExprSrc, Kind, MissingPolicy, StepDef, Task, WriteOrder};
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

#[derive(Debug, Clone)]
enum Val {
    Series(Vec<f64>),
    Frame(Option<usize>),
    Scalar(Option<f64>),
    Frames(Vec<usize>),
    Groups(Vec<(usize, usize)>),
    /// per inner step, one entry per iteration; `expect` = required iterations
    Repeat(BTreeMap<String, Vec<Option<f64>>>, usize),
    /// derived from an absent optional signal
    Absent,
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
    fn opt_num(&self, e: &Option<ExprSrc>, default: f64) -> Option<f64> {
        match e {
            None => Some(default),
            Some(x) => self.num(x),
        }
    }
    /// A range bound: rounded down, clamped to `[0, n]`.
    fn bound(&self, e: &Option<ExprSrc>, default: usize) -> Option<usize> {
        self.opt_num(e, default as f64)
            .map(|v| v.floor().clamp(0.0, self.n as f64) as usize)
    }
    fn series(&self, name: &str) -> Option<&'a [f64]> {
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
    fn frames(&self, name: &str) -> Vec<usize> {
        expr::Scope::list(self, name)
            .into_iter()
            .flatten()
            .map(|x| x as usize)
            .collect()
    }
}

/// A condition resolved to numbers for one step evaluation.
struct RCond<'a> {
    sig: &'a [f64],
    rel: f64,
    abs: bool,
    bounds: Vec<(&'static str, f64)>,
    ok: bool,
}

impl RCond<'_> {
    fn test(&self, i: usize) -> bool {
        if !self.ok {
            return false;
        }
        let mut v = self.sig[i] - self.rel;
        if self.abs {
            v = v.abs();
        }
        self.bounds.iter().all(|(op, b)| match *op {
            "lt" => v < *b,
            "le" => v <= *b,
            "gt" => v > *b,
            "ge" => v >= *b,
            _ => v == *b,
        })
    }
}

fn resolve_conds<'a>(env: &Env<'a>, conds: &[Cond]) -> Option<Vec<RCond<'a>>> {
    let mut out = Vec::new();
    for c in conds {
        let sig = env.series(&c.signal)?;
        let mut ok = true;
        let rel = match &c.relative_to {
            None => 0.0,
            Some(e) => match env.num(e) {
                Some(f) if f >= 0.0 && (f as usize) < sig.len() => sig[f as usize],
                _ => {
                    ok = false;
                    0.0
                }
            },
        };
        let mut bounds = Vec::new();
        for (k, e) in c.bounds() {
            match env.num(e) {
                Some(v) => bounds.push((k, v)),
                None => ok = false,
            }
        }
        out.push(RCond {
            sig,
            rel,
            abs: c.abs,
            bounds,
            ok,
        });
    }
    Some(out)
}

fn mask_of<'b>(conds: &'b [RCond<'b>]) -> impl Fn(usize) -> bool + 'b {
    move |i| conds.iter().all(|c| c.test(i))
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

    fn frame_out(&self, step: &str, v: Option<f64>) -> Result<Option<usize>, LabelError> {
        match v {
            None => Ok(None),
            Some(x) if x.fract() != 0.0 || x < 0.0 || x >= self.n as f64 => Err(self.fail(
                step,
                format!(
                    "frame {x} is outside the episode (frames 0..={})",
                    self.n as i64 - 1
                ),
            )),
            Some(x) => Ok(Some(x as usize)),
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
                if let StepDef::Repeat { .. } = step {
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
        let StepDef::Repeat {
            count,
            over,
            max,
            expect,
            carry,
            steps,
        } = step
        else {
            unreachable!()
        };
        let (iters, groups) = {
            let env = Env {
                task: self.task,
                sig: self.sig,
                n: self.n,
                outer: None,
                local: outer_vals,
                bind: outer_bind,
            };
            match (count, over) {
                (Some(c), _) => (env.num(c).map(|v| v.max(0.0) as usize).unwrap_or(0), None),
                (_, Some(o)) => match outer_vals.get(o) {
                    Some(Val::Groups(g)) => (g.len(), Some(g.clone())),
                    _ => (0, None),
                },
                _ => (0, None),
            }
        };
        let iters = max.map_or(iters, |m| iters.min(m));
        let need = expect.or(*max).unwrap_or(iters);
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

    fn eval_step<'e>(
        &mut self,
        env: &Env<'e>,
        name: &str,
        step: &StepDef,
    ) -> Result<Val, LabelError> {
        use StepDef::*;
        let n = self.n;
        macro_rules! sig {
            ($s:expr) => {
                match env.series($s) {
                    Some(x) => x,
                    None => {
                        let a = self.absent(name, $s);
                        return Ok(match step.kind() {
                            Kind::Frame => Val::Frame(None),
                            Kind::Scalar => Val::Scalar(None),
                            Kind::Frames => Val::Frames(vec![]),
                            Kind::Groups => Val::Groups(vec![]),
                            _ => a,
                        });
                    }
                }
            };
        }
        macro_rules! num_or_none {
            ($e:expr) => {
                match env.num($e) {
                    Some(v) => v,
                    None => return Ok(none_of(step.kind())),
                }
            };
        }
        macro_rules! bound_or_none {
            ($e:expr, $d:expr) => {
                match env.bound($e, $d) {
                    Some(v) => v,
                    None => return Ok(none_of(step.kind())),
                }
            };
        }
        macro_rules! conds_or_none {
            ($c:expr) => {
                match resolve_conds(env, $c) {
                    Some(v) => v,
                    None => {
                        for c in $c.iter() {
                            if env.series(&c.signal).is_none() {
                                self.absent(name, &c.signal);
                            }
                        }
                        return Ok(none_of(step.kind()));
                    }
                }
            };
        }
        let at = |v: f64| -> usize { v.floor().clamp(0.0, n as f64) as usize };
        Ok(match step {
            ThresholdCrossings {
                signal,
                threshold,
                closed_is_high,
                edge,
            } => {
                let s = sig!(signal);
                let t = num_or_none!(threshold);
                Val::Frames(crossings::threshold_crossings(
                    s,
                    t,
                    *closed_is_high,
                    edge.edge(),
                ))
            }
            SignFlips { signal, edge } => {
                Val::Frames(crossings::sign_flips(sig!(signal), edge.flip()))
            }
            Flag { signal, value } => {
                let (first, count) = crossings::flag_first(sig!(signal), *value);
                if count > 1 {
                    let frames: Vec<String> = sig!(signal)
                        .iter()
                        .enumerate()
                        .filter(|(_, &v)| v == *value)
                        .map(|(i, _)| i.to_string())
                        .take(10)
                        .collect();
                    self.warnings.push(format!(
                        "episode {}: {count} `{signal}` markers (frames {}); {} expects 1, using the first (frame {})",
                        self.sig.episode_index,
                        frames.join(", "),
                        self.task.name,
                        first.unwrap_or(0)
                    ));
                }
                Val::Frame(first)
            }
            Plateau {
                signal,
                at: c,
                length,
                tol,
            } => {
                let s = sig!(signal);
                let c = num_or_none!(c);
                Val::Frame(plateaus::plateau(s, at(c), *length, *tol))
            }
            Smooth { signal, width } => Val::Series(filters::smooth(sig!(signal), *width)),
            Velocity { signal } => Val::Series(filters::velocity(sig!(signal))),
            LiftApex {
                signal,
                after,
                before,
            } => {
                let s = sig!(signal);
                let a = num_or_none!(after);
                let b = bound_or_none!(before, n);
                Val::Frame(plateaus::lift_apex(s, at(a), b))
            }
            Settle { signal, after, tol } => {
                let s = sig!(signal);
                Val::Frame(plateaus::settle(s, at(num_or_none!(after)), *tol))
            }
            ReturnToStart { signal, after, tol } => {
                let s = sig!(signal);
                Val::Frame(plateaus::return_to_start(s, at(num_or_none!(after)), *tol))
            }
            RisePeak {
                signal,
                start,
                end,
                min_rise,
                drop_tol,
            } => {
                let s = sig!(signal);
                let a = at(num_or_none!(start));
                let b = bound_or_none!(end, n);
                Val::Frame(rises::first_rise_peak(s, a, b, *min_rise, *drop_tol))
            }
            RiseOnset {
                signal,
                start,
                end,
                min_rise,
                base_band,
                drop_tol,
            } => {
                let s = sig!(signal);
                let a = at(num_or_none!(start));
                let b = bound_or_none!(end, n);
                Val::Frame(rises::large_rise_onset(
                    s, a, b, *min_rise, *base_band, *drop_tol,
                ))
            }
            RunStart {
                from,
                to,
                conds,
                run,
                net,
            } => {
                let a = at(num_or_none!(from));
                let b = bound_or_none!(to, n);
                let cs = conds_or_none!(conds);
                let rs = sig!(&run.signal);
                let mut rb = Vec::new();
                for (k, e) in [
                    ("lt", &run.lt),
                    ("le", &run.le),
                    ("gt", &run.gt),
                    ("ge", &run.ge),
                ] {
                    if let Some(e) = e {
                        rb.push((k, num_or_none!(e)));
                    }
                }
                let rc = RCond {
                    sig: rs,
                    rel: 0.0,
                    abs: false,
                    bounds: rb,
                    ok: true,
                };
                let netv = match net {
                    None => None,
                    Some(nd) => {
                        let x = sig!(&nd.signal);
                        let (dir, e) = match (&nd.drop, &nd.rise) {
                            (Some(d), _) => (runs::Net::Drop, d),
                            (_, Some(r)) => (runs::Net::Rise, r),
                            _ => unreachable!("validated"),
                        };
                        Some((x, dir, num_or_none!(e)))
                    }
                };
                let point = mask_of(&cs);
                Val::Frame(runs::run_start(
                    n,
                    a,
                    b,
                    run.length,
                    &point,
                    &|j| rc.test(j),
                    netv,
                ))
            }
            ExtremumBand {
                signal,
                from,
                to,
                extremum,
                band,
            } => {
                let s = sig!(signal);
                let a = bound_or_none!(from, 0);
                let b = bound_or_none!(to, n);
                Val::Scalar(runs::extremum_band(s, a, b, extremum.ext(), *band))
            }
            FirstWhere {
                from,
                to,
                conds,
                default,
            } => {
                let a = bound_or_none!(from, 0);
                let b = bound_or_none!(to, n);
                let cs = conds_or_none!(conds);
                let m = mask_of(&cs);
                if let Some(d) = self.diag.as_mut() {
                    d.series.insert(
                        format!("{name}.mask"),
                        (0..n)
                            .map(|i| if i >= a && i < b && m(i) { 1.0 } else { 0.0 })
                            .collect(),
                    );
                }
                match (a..b).find(|&i| m(i)) {
                    Some(i) => Val::Frame(Some(i)),
                    None => match default {
                        None => Val::Frame(None),
                        Some(e) => Val::Frame(self.frame_out(name, env.num(e))?),
                    },
                }
            }
            Argmin {
                signal,
                from,
                to,
                conds,
            }
            | Argmax {
                signal,
                from,
                to,
                conds,
            } => {
                let s = sig!(signal);
                let a = bound_or_none!(from, 0);
                let b = bound_or_none!(to, n);
                let cs = conds_or_none!(conds);
                let ext = if matches!(step, Argmin { .. }) {
                    runs::Extremum::Min
                } else {
                    runs::Extremum::Max
                };
                let m = mask_of(&cs);
                let mask: Option<&dyn Fn(usize) -> bool> =
                    if cs.is_empty() { None } else { Some(&m) };
                Val::Frame(extrema::arg_extremum(s, a, b, ext, mask))
            }
            MaskGroups {
                from,
                to,
                conds,
                gap,
                max_groups,
            } => {
                let a = bound_or_none!(from, 0);
                let b = bound_or_none!(to, n);
                let cs = conds_or_none!(conds);
                let m = mask_of(&cs);
                if let Some(d) = self.diag.as_mut() {
                    d.series.insert(
                        format!("{name}.mask"),
                        (0..n)
                            .map(|i| if i >= a && i < b && m(i) { 1.0 } else { 0.0 })
                            .collect(),
                    );
                }
                Val::Groups(runs::mask_groups(n, a, b, &m, *gap, *max_groups))
            }
            SlidingWindow {
                from,
                to,
                width,
                tests,
            } => {
                if n < *width {
                    return Err(LabelError::TooShort {
                        episode: self.sig.episode_index,
                        len: n,
                        needed: *width,
                        what: format!("the {width}-frame window of step `{name}`"),
                    });
                }
                let a = bound_or_none!(from, 0);
                let b = bound_or_none!(to, n);
                let mut preds: Vec<Box<dyn Fn(f64) -> bool>> = Vec::new();
                let mut sigs = Vec::new();
                for t in tests {
                    let s = sig!(&t.signal);
                    let mut bs = Vec::new();
                    for (k, e) in [("lt", &t.lt), ("le", &t.le), ("gt", &t.gt), ("ge", &t.ge)] {
                        if let Some(e) = e {
                            bs.push((k, num_or_none!(e)));
                        }
                    }
                    let within = t.within;
                    let es = t.either_sign;
                    preds.push(Box::new(move |v: f64| {
                        let rc = bs.iter().all(|(op, b)| match *op {
                            "lt" => v < *b,
                            "le" => v <= *b,
                            "gt" => v > *b,
                            _ => v >= *b,
                        });
                        rc && within.is_none_or(|[lo, hi]| windows::in_band(v, lo, hi, es))
                    }));
                    sigs.push((s, t.stat.stat()));
                }
                let tests_v: Vec<windows::WindowTest> = sigs
                    .iter()
                    .zip(&preds)
                    .map(|(&(s, st), p)| windows::WindowTest {
                        sig: s,
                        stat: st,
                        pred: p.as_ref(),
                    })
                    .collect();
                let found = windows::sliding_first(n, a, b, *width, &tests_v);
                if let Some(d) = self.diag.as_mut() {
                    for (i, (t, (s, st))) in tests.iter().zip(&sigs).enumerate() {
                        let ser: Vec<f64> = (0..n)
                            .map(|f| {
                                if f >= a && f < b {
                                    windows::window_stat(s, f, *width, *st)
                                } else {
                                    f64::NAN
                                }
                            })
                            .collect();
                        d.series.insert(
                            format!("{name}.tests.{i}.{}({})", t.stat.as_str(), t.signal),
                            ser,
                        );
                    }
                }
                Val::Frame(found)
            }
            FirstAfter { list, after } => {
                let l = env.frames(list);
                let a = num_or_none!(after);
                Val::Frame(selection::first_after(&l, at(a)))
            }
            Nth { list, k } => {
                let l = env.frames(list);
                let k = num_or_none!(k);
                Val::Frame(if k < 0.0 {
                    None
                } else {
                    selection::nth(&l, k as usize)
                })
            }
            FromEnd { frames } => Val::Frame(selection::from_end(
                n,
                num_or_none!(frames).max(0.0) as usize,
            )),
            Offset {
                at: a,
                add,
                min,
                max,
            } => {
                let raw = num_or_none!(a) as i64;
                let add = num_or_none!(add) as i64;
                let lo = env.opt_num(min, 0.0);
                let hi = env.opt_num(max, n as f64 - 1.0);
                match (lo, hi) {
                    (Some(lo), Some(hi)) => Val::Frame(
                        selection::offset_clamped(raw, add, lo as i64, hi as i64)
                            .map(|v| v as usize)
                            .and_then(|v| (v < n).then_some(v)),
                    ),
                    _ => Val::Frame(None),
                }
            }
            ActivityStop {
                signals,
                anchor,
                after,
                width,
                threshold,
            } => {
                let mut ss = Vec::new();
                for s in signals {
                    ss.push(sig!(s));
                }
                let a = at(num_or_none!(anchor));
                let r = at(num_or_none!(after));
                Val::Frame(
                    Some(selection::activity_stop(&ss, a, r, *width, *threshold))
                        .filter(|&v| v < n),
                )
            }
            Frame(e) => Val::Frame(self.frame_out(name, env.num(e))?),
            Value(e) => Val::Scalar(env.num(e)),
            Repeat { .. } => unreachable!("handled by eval_repeat"),
        })
    }
}

fn none_of(k: Kind) -> Val {
    match k {
        Kind::Frame => Val::Frame(None),
        Kind::Scalar => Val::Scalar(None),
        Kind::Frames => Val::Frames(vec![]),
        Kind::Groups => Val::Groups(vec![]),
        _ => Val::Absent,
    }
}

/// One emitted occurrence before windows are applied.
struct Occ {
    event: String,
    trigger: Option<usize>,
    required: bool,
    label: String,
}

fn flatten(vals: &BTreeMap<String, Val>, e: &EmitDef) -> Vec<Occ> {
    if let Some(items) = &e.interleave {
        let lists: Vec<Vec<Occ>> = items.iter().map(|it| flatten(vals, it)).collect();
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
    let mut occs = Vec::new();
    for e in &task.emit {
        occs.extend(flatten(&vals, e));
    }
    // order check
    let mut seq: Vec<Occ> = Vec::new();
    for e in &task.file.expected_order {
        seq.extend(flatten(&vals, e));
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
