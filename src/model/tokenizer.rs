//! A small byte-level BPE tokenizer trained on the project's own texts (task descriptions, event
//! phrases, History strings, the pi0.5 prompt template and its state bins), for the tiny and mid
//! configs that train from random init. The real pi0.5 configs keep PaliGemma's tokenizer, which a
//! user downloads; this one exists so that a clone runs end to end with nothing beside it.
//!
//! Byte-level so every prompt encodes (no unknown token), with PaliGemma's special-token order
//! (`<pad>` = 0, `<eos>` = 1, `<bos>` = 2, `<unk>` = 3) so [`super::prompt::PromptConfig`]'s
//! defaults (pad id 0, `<bos>`) hold. Training is deterministic: the corpus is built in a fixed
//! order and the `tokenizers` BPE trainer breaks count ties by the pair itself.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, ensure, Context, Result};
use tokenizers::models::bpe::{BpeTrainerBuilder, BPE};
use tokenizers::models::TrainerWrapper;
use tokenizers::pre_tokenizers::byte_level::ByteLevel;
use tokenizers::{AddedToken, Tokenizer};

use super::memory_prompt::memory_text;
use crate::dataset::meta::Meta;
use crate::label::{self, Task};

/// PaliGemma's order, so pad id 0 and `<bos>` need no configuration.
pub const SPECIAL_TOKENS: [&str; 4] = ["<pad>", "<eos>", "<bos>", "<unk>"];

/// The smallest vocabulary worth asking for: the 256 byte symbols plus the special tokens.
pub const MIN_VOCAB: usize = 256 + SPECIAL_TOKENS.len();

/// What to train on.
#[derive(Debug, Clone)]
pub struct CorpusSpec {
    /// Folder of task rule files (`tasks/`); every task in it contributes its texts.
    pub tasks_dir: PathBuf,
    /// LeRobot datasets whose task strings join the corpus.
    pub datasets: Vec<PathBuf>,
}

/// The training texts, in a fixed order: per task, the prompt with every History prefix of the
/// event sequence (as the labeler writes them), then each dataset's task strings in prompts.
pub fn corpus(spec: &CorpusSpec) -> Result<Vec<String>> {
    let tasks = label::list_tasks(&spec.tasks_dir)?;
    ensure!(
        !tasks.is_empty(),
        "{}: no task files (*.yaml) to build the tokenizer corpus from",
        spec.tasks_dir.display()
    );
    // Every state bin appears, so the digits of "State: 0 … 255" merge like the other text.
    let states: Vec<Vec<f32>> = (0..8)
        .map(|k| {
            (0..32)
                .map(|i| -1.0 + ((k * 32 + i) as f32 + 0.5) / 128.0)
                .collect()
        })
        .collect();
    let mut out = Vec::new();
    let mut push_prompts = |task_text: &str, histories: &[String]| {
        for (i, s) in states.iter().enumerate() {
            out.push(memory_text(task_text, None, s));
            for h in histories {
                if i % 2 == 0 {
                    out.push(memory_text(task_text, Some(h), s));
                }
            }
        }
    };
    for (_, path) in &tasks {
        let task = Task::load(path).map_err(|e| anyhow!("{e}"))?;
        let h = &task.file.history;
        let mut events = task.file.events.clone();
        events.sort_by_key(|e| e.id);
        let mut histories = vec![format!("{}{}", h.prefix, h.none)];
        for n in 1..=events.len() {
            let phrases: Vec<&str> = events[..n].iter().map(|e| e.phrase.as_str()).collect();
            histories.push(format!("{}{}", h.prefix, phrases.join(&h.separator)));
        }
        let text = task
            .description
            .clone()
            .unwrap_or_else(|| task.name.clone());
        push_prompts(&text, &histories);
        push_prompts(&task.name, &histories);
    }
    for ds in &spec.datasets {
        let meta =
            Meta::load(ds).with_context(|| format!("{}: reading task strings", ds.display()))?;
        for t in &meta.tasks {
            push_prompts(t, &[]);
        }
    }
    Ok(out)
}

/// Trains a byte-level BPE of `vocab_size` entries (special tokens included) on `texts`.
pub fn train(texts: &[String], vocab_size: usize) -> Result<Tokenizer> {
    if vocab_size < MIN_VOCAB {
        bail!(
            "vocabulary size {vocab_size} is below {MIN_VOCAB} (256 byte symbols + {} special tokens)",
            SPECIAL_TOKENS.len()
        );
    }
    ensure!(!texts.is_empty(), "the tokenizer corpus is empty");
    let byte_level = ByteLevel::new(false, true, true);
    let mut tok = Tokenizer::new(BPE::default());
    tok.with_pre_tokenizer(Some(byte_level));
    tok.with_decoder(Some(byte_level));
    let mut trainer: TrainerWrapper = BpeTrainerBuilder::new()
        .vocab_size(vocab_size)
        .min_frequency(2)
        .show_progress(false)
        .special_tokens(
            SPECIAL_TOKENS
                .iter()
                .map(|t| AddedToken::from(*t, true))
                .collect(),
        )
        .initial_alphabet(ByteLevel::alphabet().into_iter().collect())
        .build()
        .into();
    tok.train(&mut trainer, texts.iter())
        .map_err(|e| anyhow!("training the tokenizer: {e}"))?;
    Ok(tok)
}

/// Trains on the corpus of `spec` and writes the tokenizer.json atomically; returns the
/// vocabulary size reached (smaller than asked when the corpus has fewer distinct merges).
pub fn train_to_file(spec: &CorpusSpec, vocab_size: usize, out: &Path) -> Result<usize> {
    let texts = corpus(spec)?;
    let tok = train(&texts, vocab_size)?;
    let json = tok
        .to_string(true)
        .map_err(|e| anyhow!("serializing the tokenizer: {e}"))?;
    crate::util::atomic::write_file(out, format!("{json}\n").as_bytes())?;
    Ok(tok.get_vocab_size(true))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn texts() -> Vec<String> {
        let mut t = Vec::new();
        for i in 0..20 {
            t.push(memory_text(
                "pick up the cup",
                Some("History: grabbed cup, lifted cup"),
                &[i as f32 / 20.0, -0.5],
            ));
        }
        t
    }

    #[test]
    fn special_ids_follow_paligemma_and_every_byte_encodes() {
        let tok = train(&texts(), 300).unwrap();
        for (i, s) in SPECIAL_TOKENS.iter().enumerate() {
            assert_eq!(tok.token_to_id(s), Some(i as u32), "{s}");
        }
        // Text never seen in training still encodes and decodes back exactly.
        let text = "Task: überraschung 🤖, State: 7;\nAction: ";
        let ids = tok.encode(text, false).unwrap().get_ids().to_vec();
        assert!(!ids.contains(&3), "byte-level BPE needs no <unk>: {ids:?}");
        assert_eq!(tok.decode(&ids, false).unwrap(), text);
    }

    #[test]
    fn training_is_deterministic_and_merges_the_corpus() {
        let a = train(&texts(), 320).unwrap().to_string(false).unwrap();
        let b = train(&texts(), 320).unwrap().to_string(false).unwrap();
        assert_eq!(a, b);
        let tok = train(&texts(), 320).unwrap();
        let n = tok
            .encode("History: grabbed cup", false)
            .unwrap()
            .get_ids()
            .len();
        assert!(
            n < "History: grabbed cup".len() / 2,
            "{n} tokens: no merges learned"
        );
    }

    #[test]
    fn too_small_a_vocabulary_is_refused() {
        let e = train(&texts(), 100).unwrap_err().to_string();
        assert!(e.contains("below 260"), "{e}");
    }
}
