use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Subcommand};

use crate::model::tokenizer::{self, CorpusSpec};

#[derive(Args, Debug)]
pub struct TokenizerArgs {
    #[command(subcommand)]
    pub command: TokenizerCommand,
}

#[derive(Subcommand, Debug)]
pub enum TokenizerCommand {
    /// Train a small byte-level BPE tokenizer on the task files' texts (for models trained from scratch).
    Train(TrainArgs),
}

#[derive(Args, Debug)]
#[command(
    after_help = "The corpus is every task file's description and name, the History strings its events \
produce (prefix, separator and `none` as the task file says), the pi0.5 prompt template with every \
state bin 0..255, and the task strings of the --dataset folders. Special tokens follow PaliGemma's \
order (<pad> = 0, <eos> = 1, <bos> = 2, <unk> = 3), so the default prompt settings apply. The same \
inputs give the same bytes.\n\n\
The shipped configs/tokenizers/unimem-tasks.tokenizer.json was made with:\n  \
unimem tokenizer train --out configs/tokenizers/unimem-tasks.tokenizer.json \\\n    \
--dataset data-samples/xarm_tapscooppour_v21 --dataset data-samples/panda_sim_v30\n\n\
Real pi0.5 checkpoints need PaliGemma's own tokenizer.json: this one only suits models trained from \
random init (tiny, mid)."
)]
pub struct TrainArgs {
    /// Where to write the tokenizer.json.
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Vocabulary size, special tokens included (at least 260: 256 bytes + 4 specials).
    #[arg(long, default_value_t = 1024)]
    pub vocab_size: usize,
    /// Task rule files whose texts make the corpus. Default: ./tasks (or $UNIMEM_TASKS).
    #[arg(long, value_name = "DIR")]
    pub tasks: Option<PathBuf>,
    /// LeRobot datasets whose task strings join the corpus (repeatable).
    #[arg(long, value_name = "DIR")]
    pub dataset: Vec<PathBuf>,
}

pub fn run(a: TokenizerArgs) -> Result<()> {
    match a.command {
        TokenizerCommand::Train(t) => {
            let spec = CorpusSpec {
                tasks_dir: t.tasks.unwrap_or_else(|| crate::util::repo_dir("tasks")),
                datasets: t.dataset,
            };
            let n = tokenizer::train_to_file(&spec, t.vocab_size, &t.out)?;
            eprintln!("wrote {} ({n} entries)", t.out.display());
            Ok(())
        }
    }
}
