//! pi0.5 prompt tokenisation through a Hugging Face `tokenizer.json`.
//!
//! pi05 format: `BOS + "Task: {clean}, State: {bins};\nAction: "`; pi0 format (used by
//! pi05_libero): `BOS + encode(clean) + encode("\n")`. Right-padded with `pad_id` to `max_len`.

use std::path::Path;

use anyhow::{anyhow, Context, Result};
use serde::{Deserialize, Serialize};
use tokenizers::Tokenizer;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PromptConfig {
    pub max_len: usize,
    /// pi05 format with the discretised state (false: pi0 format, no state).
    pub discrete_state: bool,
    /// Padding id (PaliGemma: 0 = `<pad>`).
    pub pad_id: u32,
    /// BOS token text; `None` = `<bos>` (Gemma), else `<s>` (Llama-style files).
    pub bos_token: Option<String>,
}

impl Default for PromptConfig {
    fn default() -> Self {
        Self {
            max_len: 200,
            discrete_state: true,
            pad_id: 0,
            bos_token: None,
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Prompt {
    /// Exactly `max_len` ids.
    pub ids: Vec<u32>,
    /// True on real tokens.
    pub mask: Vec<bool>,
    /// The prompt was longer than `max_len` and was cut.
    pub truncated: bool,
    /// The text that was encoded (pi05 format) or the cleaned task (pi0 format).
    pub text: String,
}

/// `digitize(x, linspace(-1, 1, 257)[:-1]) - 1`: 0..=255, or -1 below -1.
pub fn discretize_state(state: &[f32]) -> Vec<i32> {
    state
        .iter()
        .map(|&x| {
            let x = x as f64;
            // Number of left bin edges <= x, minus one (the edges are exact in binary).
            let mut n = 0i32;
            for i in 0..256 {
                if -1.0 + 2.0 * i as f64 / 256.0 <= x {
                    n += 1;
                } else {
                    break;
                }
            }
            n - 1
        })
        .collect()
}

/// openpi's cleaning: strip, `_` -> space, newline -> space.
pub fn clean_task(task: &str) -> String {
    task.trim().replace(['_', '\n'], " ")
}

/// The pi05 prompt string (state must already be quantile-normalised and un-padded).
pub fn pi05_text(task: &str, state: &[f32]) -> String {
    let bins: Vec<String> = discretize_state(state)
        .iter()
        .map(|b| b.to_string())
        .collect();
    format!(
        "Task: {}, State: {};\nAction: ",
        clean_task(task),
        bins.join(" ")
    )
}

pub struct PromptBuilder {
    tok: Tokenizer,
    bos: u32,
    pub cfg: PromptConfig,
}

impl PromptBuilder {
    pub fn from_file(path: &Path, cfg: PromptConfig) -> Result<Self> {
        let tok = Tokenizer::from_file(path)
            .map_err(|e| anyhow!("loading tokenizer {}: {e}", path.display()))?;
        Self::new(tok, cfg).with_context(|| format!("tokenizer {}", path.display()))
    }

    pub fn new(tok: Tokenizer, cfg: PromptConfig) -> Result<Self> {
        let bos = match &cfg.bos_token {
            Some(t) => tok
                .token_to_id(t)
                .with_context(|| format!("BOS token `{t}` not in the vocabulary"))?,
            None => tok
                .token_to_id("<bos>")
                .or_else(|| tok.token_to_id("<s>"))
                .context("no BOS token (`<bos>` or `<s>`) in the vocabulary")?,
        };
        Ok(Self { tok, bos, cfg })
    }

    pub fn bos_id(&self) -> u32 {
        self.bos
    }

    pub fn tokenizer(&self) -> &Tokenizer {
        &self.tok
    }

    fn encode(&self, text: &str) -> Result<Vec<u32>> {
        let enc = self
            .tok
            .encode(text, false)
            .map_err(|e| anyhow!("tokenizing {text:?}: {e}"))?;
        Ok(enc.get_ids().to_vec())
    }

    /// Builds the padded prompt. `state` is ignored in pi0 format.
    pub fn build(&self, task: &str, state: Option<&[f32]>) -> Result<Prompt> {
        let mut ids = vec![self.bos];
        let text = if self.cfg.discrete_state {
            let state = state.context("pi05 prompt format needs the normalised state")?;
            let text = pi05_text(task, state);
            ids.extend(self.encode(&text)?);
            text
        } else {
            let clean = clean_task(task);
            ids.extend(self.encode(&clean)?);
            ids.extend(self.encode("\n")?);
            clean
        };
        let n = self.cfg.max_len;
        let truncated = ids.len() > n;
        ids.truncate(n);
        let real = ids.len();
        ids.resize(n, self.cfg.pad_id);
        let mask = (0..n).map(|i| i < real).collect();
        Ok(Prompt {
            ids,
            mask,
            truncated,
            text,
        })
    }
}
