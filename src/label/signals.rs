//! Robot signal maps (`labelers/<robot>.yaml`): dataset columns → named signals in fixed units.
//!
//! The engine never reads parquet. Its input is a [`RawEpisode`] the dataset layer fills.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::locate::{yaml_error, RuleError};
use super::LabelError;

/// One dataset column of one episode, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct RawColumn {
    pub dim: usize,
    /// `values.len() == len * dim`
    pub values: Vec<f64>,
}

/// One episode as the labeler sees it: dataset column name → data.
#[derive(Debug, Clone, PartialEq)]
pub struct RawEpisode {
    pub episode_index: i64,
    pub fps: f64,
    pub len: usize,
    pub columns: BTreeMap<String, RawColumn>,
}

/// Which column(s) a signal reads: one name, or alternatives tried in order.
#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
pub enum ColumnRef {
    One(String),
    AnyOf(Vec<String>),
}

impl ColumnRef {
    pub fn names(&self) -> Vec<String> {
        match self {
            ColumnRef::One(s) => vec![s.clone()],
            ColumnRef::AnyOf(v) => v.clone(),
        }
    }
}

/// Unit conversions a signal may apply to its raw value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Convert {
    None,
    MToMm,
    MmToM,
    RadToDeg,
    DegToRad,
}

impl Convert {
    fn factor(self) -> f64 {
        match self {
            Convert::None => 1.0,
            Convert::MToMm => 1000.0,
            Convert::MmToM => 0.001,
            Convert::RadToDeg => 180.0 / std::f64::consts::PI,
            Convert::DegToRad => std::f64::consts::PI / 180.0,
        }
    }
}

/// How a rotation is stored in a column.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RotationKind {
    QuatXyzw,
    QuatWxyz,
    /// rotation vector (axis × angle, radians)
    AxisAngle,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RpyComponent {
    Roll,
    Pitch,
    Yaw,
}

/// Roll/pitch/yaw (ZYX Tait-Bryan, radians before `unit` conversion) from a rotation.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RotationSpec {
    pub kind: RotationKind,
    /// first dimension of the rotation inside the column (4 dims for quaternions, 3 for axis-angle)
    pub start: usize,
    pub component: RpyComponent,
}

/// One named signal.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SignalSpec {
    pub column: ColumnRef,
    /// dimension inside the column (ignored with `rotation`)
    #[serde(default)]
    pub index: usize,
    /// unit after conversion: mm, m, deg, rad, gripper, flag, cmd, raw
    pub unit: String,
    #[serde(default = "convert_none")]
    pub convert: Convert,
    #[serde(default)]
    pub rotation: Option<RotationSpec>,
    /// multiplier applied after `convert`
    #[serde(default = "one")]
    pub scale: f64,
    #[serde(default)]
    pub offset: f64,
    /// unwrap angle jumps (period from `unit`: 360 for deg, 2π for rad)
    #[serde(default)]
    pub unwrap: bool,
    /// map into `[lo, hi)` modulo `hi - lo`, e.g. `[0, 360]` for the authors' "mod 360°" angles
    #[serde(default)]
    pub wrap: Option<[f64; 2]>,
    /// a missing column makes the signal absent instead of an error
    #[serde(default)]
    pub optional: bool,
    #[serde(default)]
    pub description: Option<String>,
}

fn convert_none() -> Convert {
    Convert::None
}
fn one() -> f64 {
    1.0
}

/// Auto-detection: all of `all` present and none of `none`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MatchSpec {
    #[serde(default)]
    pub all: Vec<String>,
    #[serde(default)]
    pub none: Vec<String>,
}

/// One file as written; with `extends`, an absent key means "the parent's".
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct LabelerFile {
    labeler: String,
    #[serde(default)]
    extends: Option<String>,
    #[serde(default)]
    description: Option<String>,
    #[serde(default)]
    fps: Option<f64>,
    #[serde(rename = "match", default)]
    matching: Option<MatchSpec>,
    #[serde(default)]
    signals: Option<BTreeMap<String, SignalSpec>>,
}

/// A loaded robot signal map.
#[derive(Debug, Clone)]
pub struct Labeler {
    pub name: String,
    pub description: Option<String>,
    pub path: PathBuf,
    /// nominal frame rate of the layout, informational
    pub fps: Option<f64>,
    pub matching: MatchSpec,
    pub signals: BTreeMap<String, SignalSpec>,
    /// the labeler this one `extends:` (its file is `path`'s sibling)
    pub extends: Option<String>,
}

pub const UNITS: &[&str] = &["mm", "m", "deg", "rad", "gripper", "flag", "cmd", "raw"];

impl Labeler {
    pub fn load(path: &Path) -> Result<Labeler, RuleError> {
        let text = std::fs::read_to_string(path).map_err(|e| RuleError::io(path, &e))?;
        Self::resolve(&text, path, true, &mut Vec::new())
    }

    /// Parse and validate a labeler from text; `path` names it in errors, and its folder
    /// holds the labeler it `extends:`.
    pub fn parse(text: &str, path: &Path) -> Result<Labeler, RuleError> {
        Self::resolve(text, path, false, &mut Vec::new())
    }

    /// One file, then its `extends:` parent applied beneath it. `chain` names the labelers
    /// that led here (the loaded one first), so a cycle is an error, not endless recursion.
    fn resolve(
        text: &str,
        path: &Path,
        check_stem: bool,
        chain: &mut Vec<String>,
    ) -> Result<Labeler, RuleError> {
        let f = Self::parse_file(text, path)?;
        let err = |keys: &[&str], msg: String| RuleError::at(path, text, keys, msg);
        let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
        if check_stem && f.labeler != stem {
            return Err(err(
                &["labeler"],
                format!(
                    "labeler `{}` must live in {}.yaml (the file is {stem}.yaml)",
                    f.labeler, f.labeler
                ),
            ));
        }
        let Some(parent) = f.extends.clone() else {
            let Some(signals) = f.signals else {
                return Err(err(
                    &["labeler"],
                    "a labeler needs `signals:` (or `extends:` another labeler)".into(),
                ));
            };
            return Ok(Labeler {
                name: f.labeler,
                description: f.description,
                path: path.to_path_buf(),
                fps: f.fps,
                matching: f.matching.unwrap_or_default(),
                signals,
                extends: None,
            });
        };
        if parent == f.labeler {
            return Err(err(
                &["extends"],
                format!("labeler `{parent}` extends itself"),
            ));
        }
        chain.push(f.labeler.clone());
        if chain.contains(&parent) {
            return Err(err(
                &["extends"],
                format!(
                    "`extends:` makes a cycle: {} extends {parent}",
                    chain.join(" extends ")
                ),
            ));
        }
        // the same lookup as `load_labeler`: a file stem in the same folder
        let dir = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d,
            _ => Path::new("."),
        };
        let all = super::list_labelers(dir).map_err(|e| {
            err(
                &["extends"],
                format!("cannot look up labeler `{parent}`: {e:#}"),
            )
        })?;
        let Some((_, parent_path)) = all.iter().find(|(n, _)| *n == parent) else {
            let names: Vec<_> = all
                .iter()
                .map(|(n, _)| n.as_str())
                .filter(|n| *n != f.labeler && *n != stem)
                .collect();
            return Err(err(
                &["extends"],
                format!(
                    "no labeler `{parent}` to extend in {} (available: {})",
                    dir.display(),
                    if names.is_empty() {
                        "none".into()
                    } else {
                        names.join(", ")
                    }
                ),
            ));
        };
        let parent_text =
            std::fs::read_to_string(parent_path).map_err(|e| RuleError::io(parent_path, &e))?;
        let base = Self::resolve(&parent_text, parent_path, true, chain)?;
        let mut signals = base.signals;
        // a child's entry replaces the parent's whole entry: fields never mix across files
        signals.extend(f.signals.unwrap_or_default());
        Ok(Labeler {
            name: f.labeler,
            description: f.description.or(base.description),
            path: path.to_path_buf(),
            fps: f.fps.or(base.fps),
            matching: f.matching.unwrap_or(base.matching),
            signals,
            extends: Some(parent),
        })
    }

    /// One file's own keys, its signals validated against its own text (so errors point
    /// into the file that wrote them).
    fn parse_file(text: &str, path: &Path) -> Result<LabelerFile, RuleError> {
        let f: LabelerFile =
            serde_norway::from_str(text).map_err(|e| yaml_error(path, text, &e))?;
        let err = |keys: &[&str], msg: String| RuleError::at(path, text, keys, msg);
        let signals = f.signals.as_ref();
        if f.extends.is_none() && signals.is_some_and(BTreeMap::is_empty) {
            return Err(err(
                &["signals"],
                "a labeler needs at least one signal".into(),
            ));
        }
        for (name, s) in signals.into_iter().flatten() {
            if !UNITS.contains(&s.unit.as_str()) {
                return Err(err(
                    &["signals", name, "unit"],
                    format!("unknown unit `{}` (known: {})", s.unit, UNITS.join(", ")),
                ));
            }
            if s.unwrap && !(s.unit == "deg" || s.unit == "rad") {
                return Err(err(
                    &["signals", name, "unwrap"],
                    format!("`unwrap` needs unit deg or rad, not `{}`", s.unit),
                ));
            }
            if let Some([lo, hi]) = s.wrap {
                if hi <= lo {
                    return Err(err(
                        &["signals", name, "wrap"],
                        format!("`wrap` [{lo}, {hi}] is empty"),
                    ));
                }
                if s.unwrap {
                    return Err(err(
                        &["signals", name, "wrap"],
                        "use either `wrap` or `unwrap`, not both".into(),
                    ));
                }
            }
            if s.rotation.is_some() && !(s.unit == "deg" || s.unit == "rad") {
                return Err(err(
                    &["signals", name, "rotation"],
                    "a rotation signal needs unit deg or rad".into(),
                ));
            }
            if s.rotation.is_some() && s.convert != Convert::None {
                return Err(err(
                    &["signals", name, "convert"],
                    "`convert` does not apply to a rotation (its unit picks deg or rad)".into(),
                ));
            }
            if s.column.names().is_empty() {
                return Err(err(
                    &["signals", name, "column"],
                    "empty column list".into(),
                ));
            }
        }
        Ok(f)
    }

    /// Does a dataset with these columns fit this labeler's `match` rule?
    pub fn matches(&self, columns: &BTreeSet<String>) -> bool {
        let all: Vec<String> = if self.matching.all.is_empty() {
            // default: every non-optional signal's first column
            self.signals
                .values()
                .filter(|s| !s.optional)
                .map(|s| s.column.names()[0].clone())
                .collect()
        } else {
            self.matching.all.clone()
        };
        all.iter().all(|c| columns.contains(c))
            && !self.matching.none.iter().any(|c| columns.contains(c))
    }

    /// The dataset columns this labeler may read (for the reader's projection).
    pub fn columns(&self, only: Option<&BTreeSet<String>>) -> BTreeSet<String> {
        self.signals
            .iter()
            .filter(|(n, _)| only.is_none_or(|o| o.contains(*n)))
            .flat_map(|(_, s)| s.column.names())
            .collect()
    }

    /// Build the named signals of one episode. `only` restricts to the signals a task needs.
    pub fn extract(
        &self,
        ep: &RawEpisode,
        only: Option<&BTreeSet<String>>,
    ) -> Result<Signals, LabelError> {
        let mut out = Signals {
            episode_index: ep.episode_index,
            fps: ep.fps,
            len: ep.len,
            map: BTreeMap::new(),
            units: BTreeMap::new(),
            absent: BTreeSet::new(),
        };
        for (name, spec) in &self.signals {
            if only.is_some_and(|o| !o.contains(name)) {
                continue;
            }
            let tried = spec.column.names();
            let Some((col_name, col)) = tried
                .iter()
                .find_map(|c| ep.columns.get(c).map(|col| (c.clone(), col)))
            else {
                if spec.optional {
                    out.absent.insert(name.clone());
                    continue;
                }
                return Err(LabelError::MissingSignal {
                    episode: ep.episode_index,
                    signal: name.clone(),
                    labeler: self.name.clone(),
                    tried,
                    available: ep.columns.keys().cloned().collect(),
                });
            };
            let v = extract_one(name, spec, &col_name, col, ep)?;
            out.map.insert(name.clone(), v);
            out.units.insert(name.clone(), spec.unit.clone());
        }
        Ok(out)
    }
}

fn extract_one(
    name: &str,
    spec: &SignalSpec,
    col_name: &str,
    col: &RawColumn,
    ep: &RawEpisode,
) -> Result<Vec<f64>, LabelError> {
    let bad = |detail: String| LabelError::BadColumn {
        episode: ep.episode_index,
        column: col_name.to_string(),
        detail,
    };
    if col.dim == 0 || col.values.len() != ep.len * col.dim {
        return Err(bad(format!(
            "holds {} values, expected len {} × dim {}",
            col.values.len(),
            ep.len,
            col.dim
        )));
    }
    let need = match &spec.rotation {
        Some(r) => {
            r.start
                + if r.kind == RotationKind::AxisAngle {
                    3
                } else {
                    4
                }
        }
        None => spec.index + 1,
    };
    if need > col.dim {
        return Err(bad(format!(
            "signal `{name}` needs {need} dimension(s), the column has {}",
            col.dim
        )));
    }
    let d = col.dim;
    let mut v = Vec::with_capacity(ep.len);
    if spec.rotation.is_none() {
        // plain column: one multiply-add per frame
        let k = spec.convert.factor() * spec.scale;
        v.extend(
            col.values
                .iter()
                .skip(spec.index)
                .step_by(d)
                .map(|x| x * k + spec.offset),
        );
        if let Some(f) = v.iter().position(|x| x.is_nan()) {
            return Err(LabelError::NanInSignal {
                episode: ep.episode_index,
                signal: name.to_string(),
                column: col_name.to_string(),
                frame: f,
            });
        }
        if let Some([lo, hi]) = spec.wrap {
            v.iter_mut().for_each(|x| *x = wrap(*x, lo, hi));
        }
        if spec.unwrap {
            unwrap(
                &mut v,
                if spec.unit == "deg" {
                    360.0
                } else {
                    std::f64::consts::TAU
                },
            );
        }
        return Ok(v);
    }
    for f in 0..ep.len {
        let row = &col.values[f * d..(f + 1) * d];
        let x = match &spec.rotation {
            None => row[spec.index] * spec.convert.factor(),
            Some(r) => {
                let q = match r.kind {
                    RotationKind::QuatXyzw => [
                        row[r.start],
                        row[r.start + 1],
                        row[r.start + 2],
                        row[r.start + 3],
                    ],
                    RotationKind::QuatWxyz => [
                        row[r.start + 1],
                        row[r.start + 2],
                        row[r.start + 3],
                        row[r.start],
                    ],
                    RotationKind::AxisAngle => {
                        axis_angle_to_quat([row[r.start], row[r.start + 1], row[r.start + 2]])
                    }
                };
                let rpy = quat_to_rpy(q);
                let a = match r.component {
                    RpyComponent::Roll => rpy[0],
                    RpyComponent::Pitch => rpy[1],
                    RpyComponent::Yaw => rpy[2],
                };
                if spec.unit == "deg" {
                    a.to_degrees()
                } else {
                    a
                }
            }
        };
        let x = x * spec.scale + spec.offset;
        if x.is_nan() {
            return Err(LabelError::NanInSignal {
                episode: ep.episode_index,
                signal: name.to_string(),
                column: col_name.to_string(),
                frame: f,
            });
        }
        v.push(x);
    }
    if let Some([lo, hi]) = spec.wrap {
        v.iter_mut().for_each(|x| *x = wrap(*x, lo, hi));
    }
    if spec.unwrap {
        unwrap(
            &mut v,
            if spec.unit == "deg" {
                360.0
            } else {
                std::f64::consts::TAU
            },
        );
    }
    Ok(v)
}

/// `x` mapped into `[lo, hi)` modulo `hi - lo`.
pub fn wrap(x: f64, lo: f64, hi: f64) -> f64 {
    let r = lo + (x - lo).rem_euclid(hi - lo);
    if r >= hi {
        lo
    } else {
        r
    }
}

/// numpy-style unwrap: add multiples of the period so consecutive steps stay within half of it.
pub fn unwrap(v: &mut [f64], period: f64) {
    let mut shift = 0.0;
    for i in 1..v.len() {
        let raw_prev = v[i - 1] - shift;
        let d = v[i] - raw_prev;
        let half = period / 2.0;
        let mut dd = (d + half).rem_euclid(period) - half;
        if dd == -half && d > 0.0 {
            dd = half;
        }
        shift += dd - d;
        v[i] += shift;
    }
}

/// Quaternion (x, y, z, w) → roll, pitch, yaw in radians (ZYX).
pub fn quat_to_rpy(q: [f64; 4]) -> [f64; 3] {
    let [x, y, z, w] = q;
    let n = (x * x + y * y + z * z + w * w).sqrt();
    let (x, y, z, w) = if n > 0.0 {
        (x / n, y / n, z / n, w / n)
    } else {
        (x, y, z, w)
    };
    let roll = (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y));
    let pitch = (2.0 * (w * y - z * x)).clamp(-1.0, 1.0).asin();
    let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
    [roll, pitch, yaw]
}

/// Rotation vector → quaternion (x, y, z, w).
pub fn axis_angle_to_quat(v: [f64; 3]) -> [f64; 4] {
    let a = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    if a < 1e-12 {
        return [0.0, 0.0, 0.0, 1.0];
    }
    let s = (a / 2.0).sin() / a;
    [v[0] * s, v[1] * s, v[2] * s, (a / 2.0).cos()]
}

/// Named per-frame signals of one episode, in the labeler's units.
#[derive(Debug, Clone)]
pub struct Signals {
    pub episode_index: i64,
    pub fps: f64,
    pub len: usize,
    pub map: BTreeMap<String, Vec<f64>>,
    pub units: BTreeMap<String, String>,
    /// optional signals whose column the episode lacks
    pub absent: BTreeSet<String>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quat_rpy_roundtrip_known_angles() {
        // 90° about x
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let r = quat_to_rpy([h, 0.0, 0.0, h]);
        assert!(
            (r[0] - std::f64::consts::FRAC_PI_2).abs() < 1e-12
                && r[1].abs() < 1e-12
                && r[2].abs() < 1e-12
        );
        let r = quat_to_rpy([0.0, 0.0, h, h]);
        assert!((r[2] - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        let q = axis_angle_to_quat([0.0, std::f64::consts::FRAC_PI_4, 0.0]);
        let r = quat_to_rpy(q);
        assert!((r[1] - std::f64::consts::FRAC_PI_4).abs() < 1e-12);
        assert_eq!(axis_angle_to_quat([0.0; 3]), [0.0, 0.0, 0.0, 1.0]);
    }

    #[test]
    fn wrap_into_range() {
        assert_eq!(wrap(-179.0, 0.0, 360.0), 181.0);
        assert_eq!(wrap(360.0, 0.0, 360.0), 0.0);
        assert_eq!(wrap(725.0, 0.0, 360.0), 5.0);
        assert_eq!(wrap(180.0, -180.0, 180.0), -180.0);
        assert_eq!(wrap(-0.0, 0.0, 360.0), 0.0);
    }

    #[test]
    fn unwrap_removes_jumps() {
        let mut v = vec![170.0, 179.0, -179.0, -170.0, 175.0];
        unwrap(&mut v, 360.0);
        assert_eq!(v, vec![170.0, 179.0, 181.0, 190.0, 175.0]);
        let mut e: Vec<f64> = vec![];
        unwrap(&mut e, 360.0);
    }
}
