//! `unimem sim table`: the closed-loop ablation table (robosuite tasks × memory modes) from one
//! config, by running the pipeline's own subcommands as subprocesses of this binary, so the table
//! is exactly what a user gets from `unimem sim demos`, `label`, `train`, `export` and `deploy`.
//!
//! Every stage gets a folder `OUT/<stage>/<task>[-<mode>]-<key12>`, where the key is a SHA-256
//! over the stage name, its inputs (canonical JSON) and the upstream stage's key. A stage writes
//! `DONE.json` last (atomically); a folder with it is skipped on the next run, one without it is
//! redone (training resumes from its newest checkpoint). Each finished eval gives a cell file
//! `OUT/cells/<task>-<mode>.json`; the results (markdown + PNG) are drawn from the cell files
//! alone. With `jobs` > 1 up to that many stage chains run at once (a task's demos → label; a
//! cell's train → export → eval, after its task's labels; see `jobs.rs`); what is written does
//! not depend on it. See docs/sim.md, "The ablation table".

mod config;
mod jobs;
mod results;
mod run;
mod stage;
mod stats;

pub use config::{
    select, DemosConfig, EvalConfig, QuickConfig, Selection, TableConfig, TableOptions, SIM_TASKS,
};
pub use results::{results_markdown, results_png, Cell, ResultsNotes};
pub use run::{run_table, safetensors_params, train_metrics, TableOutcome};
pub use stage::{git_commit, log_tail, Done};
pub use stats::{
    canonical_json, check_eval_seeds, deep_merge, demo_seeds, metric_interval, parse_report,
    stage_key, wilson, DeployReport, Interval, ReportRollout, ReportSummary, WILSON_Z,
};
