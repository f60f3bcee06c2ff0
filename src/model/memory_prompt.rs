//! The UniMem prompt (reference `tokenizer.py`, pi0.5 branch; spec §1 "How the history reaches
//! the prompt"): `Task: {task}, {History: …}, State: {bins};\nAction: `, tokenised with BOS.
//! Without a history key the plain pi0.5 text is used.

use anyhow::{anyhow, Result};

use super::prompt::{clean_task, discretize_state, Prompt, PromptBuilder};

/// Prompt text. `history` is the full `phase_history` string (e.g. `History: grabbed box`);
/// `None` = no history key (plain pi0.5 text). Text dropout passes the format's `none` text.
/// The History string arrives rendered (`label::history::HistoryFormat`), so its format is the
/// task's, never fixed here.
pub fn memory_text(task: &str, history: Option<&str>, state: &[f32]) -> String {
    let bins: Vec<String> = discretize_state(state)
        .iter()
        .map(|b| b.to_string())
        .collect();
    match history {
        Some(h) => format!(
            "Task: {}, {}, State: {};\nAction: ",
            clean_task(task),
            h,
            bins.join(" ")
        ),
        None => format!(
            "Task: {}, State: {};\nAction: ",
            clean_task(task),
            bins.join(" ")
        ),
    }
}

/// Tokenises [`memory_text`] with BOS, right-pads to `max_len` (tail cut, flagged `truncated`).
pub fn build_memory_prompt(
    pb: &PromptBuilder,
    task: &str,
    history: Option<&str>,
    state: &[f32],
) -> Result<Prompt> {
    let text = memory_text(task, history, state);
    let enc = pb
        .tokenizer()
        .encode(text.as_str(), false)
        .map_err(|e| anyhow!("tokenizing {text:?}: {e}"))?;
    let mut ids = vec![pb.bos_id()];
    ids.extend_from_slice(enc.get_ids());
    let n = pb.cfg.max_len;
    let truncated = ids.len() > n;
    ids.truncate(n);
    let real = ids.len();
    ids.resize(n, pb.cfg.pad_id);
    let mask = (0..n).map(|i| i < real).collect();
    Ok(Prompt {
        ids,
        mask,
        truncated,
        text,
    })
}
