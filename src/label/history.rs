//! Per-frame event labels and "History: …" strings, and the one History format that the labeler,
//! the training samples, the exported bundle and the runtime all render with.

use serde::{Deserialize, Serialize};

/// The null label.
pub const NULL_LABEL: i64 = -1;

/// Per-frame history strings, stored once per distinct value.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct History {
    /// distinct strings in order of first appearance
    pub values: Vec<String>,
    /// per frame: index into `values`
    pub per_frame: Vec<u32>,
}

impl History {
    pub fn frame(&self, i: usize) -> &str {
        &self.values[self.per_frame[i] as usize]
    }
    pub fn len(&self) -> usize {
        self.per_frame.len()
    }
    pub fn is_empty(&self) -> bool {
        self.per_frame.is_empty()
    }
    /// One owned string per frame.
    pub fn to_strings(&self) -> Vec<String> {
        self.per_frame
            .iter()
            .map(|&i| self.values[i as usize].clone())
            .collect()
    }
}

/// How History strings are rendered: `prefix + phrases.join(separator)`, or `none` before the
/// first event. A task file sets it (`history: {prefix, separator, none}`); the labeled dataset
/// stores it (`meta/unimem_labels.json`), training carries it into the bundle, and the runtime
/// renders its memory with it, so a policy is served the strings it was trained on.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HistoryFormat {
    pub prefix: String,
    pub separator: String,
    pub none: String,
}

impl Default for HistoryFormat {
    /// The reference's format: `History: a, b`, and `History: none` before any event.
    fn default() -> Self {
        HistoryFormat {
            prefix: "History: ".into(),
            separator: ", ".into(),
            none: "History: none".into(),
        }
    }
}

impl HistoryFormat {
    /// The History string of `phrases` in order.
    pub fn render<S: AsRef<str>>(&self, phrases: &[S]) -> String {
        if phrases.is_empty() {
            return self.none.clone();
        }
        let p: Vec<&str> = phrases.iter().map(|s| s.as_ref()).collect();
        format!("{}{}", self.prefix, p.join(&self.separator))
    }
}

/// Window `[t - back, t + forward]` clamped to `[0, n-1]`; `None` when empty.
pub fn window(t: usize, back: i64, forward: i64, n: usize) -> Option<[usize; 2]> {
    if n == 0 {
        return None;
    }
    let a = (t as i64 - back).max(0);
    let b = (t as i64 + forward).min(n as i64 - 1);
    (a <= b).then_some([a as usize, b as usize])
}

/// Write windows in order; a later write wins where windows overlap.
pub fn labels(n: usize, windows: &[(i64, Option<[usize; 2]>)]) -> Vec<i64> {
    let mut out = vec![NULL_LABEL; n];
    for (id, w) in windows {
        if let Some([a, b]) = w {
            out[*a..=*b].fill(*id);
        }
    }
    out
}

/// Phrases become visible at their activation frame. Activations are stably sorted by frame;
/// each frame lists every phrase with `activation <= frame`, in that order.
pub fn history(n: usize, activations: &[(i64, &str)], fmt: &HistoryFormat) -> History {
    let mut acts: Vec<(i64, &str)> = activations.to_vec();
    acts.sort_by_key(|a| a.0); // stable
    let mut values = vec![fmt.none.clone()];
    let mut per_frame = Vec::with_capacity(n);
    let mut shown = 0usize;
    let mut cur = fmt.prefix.clone();
    for f in 0..n as i64 {
        let before = shown;
        while shown < acts.len() && acts[shown].0 <= f {
            if shown > 0 {
                cur.push_str(&fmt.separator);
            }
            cur.push_str(acts[shown].1);
            shown += 1;
        }
        if shown != before {
            values.push(cur.clone());
        }
        per_frame.push(if shown == 0 {
            0
        } else {
            (values.len() - 1) as u32
        });
    }
    History { values, per_frame }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fmt() -> HistoryFormat {
        HistoryFormat::default()
    }

    #[test]
    fn render_matches_the_per_frame_strings() {
        let f = HistoryFormat {
            prefix: "Done: ".into(),
            separator: "; ".into(),
            none: "Done: nothing".into(),
        };
        let h = history(3, &[(1, "a"), (2, "b")], &f);
        assert_eq!(h.frame(0), f.render::<&str>(&[]));
        assert_eq!(h.frame(1), f.render(&["a"]));
        assert_eq!(h.frame(2), f.render(&["a", "b"]));
        assert_eq!(h.frame(2), "Done: a; b");
    }

    #[test]
    fn windows_clamp_and_negative_back() {
        assert_eq!(window(10, 1, 50, 30), Some([9, 29]));
        assert_eq!(window(0, 5, 2, 30), Some([0, 2]));
        assert_eq!(window(10, -5, 31, 100), Some([15, 41]));
        assert_eq!(window(29, -5, 31, 30), None); // starts past the end
        assert_eq!(window(0, 0, 0, 0), None);
    }

    #[test]
    fn later_window_wins() {
        let l = labels(6, &[(0, Some([0, 3])), (1, Some([2, 4])), (2, None)]);
        assert_eq!(l, vec![0, 0, 1, 1, 1, -1]);
    }

    #[test]
    fn history_strings() {
        let h = history(5, &[(3, "b"), (1, "a"), (3, "c"), (9, "never")], &fmt());
        let s = h.to_strings();
        assert_eq!(s[0], "History: none");
        assert_eq!(s[1], "History: a");
        assert_eq!(s[2], "History: a");
        assert_eq!(s[3], "History: a, b, c");
        assert_eq!(h.values.len(), 3);
        // repeated phrases repeat
        let h = history(3, &[(0, "x"), (1, "x")], &fmt());
        assert_eq!(h.frame(2), "History: x, x");
        assert_eq!(history(0, &[], &fmt()).len(), 0);
    }
}
