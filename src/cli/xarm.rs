//! `unimem xarm-sim` and `unimem xarm ...`: thin wrappers over `robots::xarm`.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{bail, Context, Result};

use crate::robots::xarm::replay::{self, ReplayAction, ReplayOptions};
use crate::robots::xarm::report::ReportKind;
use crate::robots::xarm::{
    bench, ClientConfig, Mode, SafeArm, Safety, SafetyConfig, SimConfig, XArmClient,
};

/// `unimem xarm-sim`: a loopback xArm6 controller.
#[derive(Debug, Clone, clap::Args)]
pub struct XarmSimArgs {
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    /// Command port (the SDK always uses 502, which needs root).
    #[arg(long, default_value_t = 502)]
    pub port: u16,
    #[arg(long, default_value_t = 30000)]
    pub realtime_port: u16,
    #[arg(long, default_value_t = 30003)]
    pub real_port: u16,
    #[arg(long, default_value_t = 30001)]
    pub normal_port: u16,
    #[arg(long, default_value_t = 30002)]
    pub rich_port: u16,
    /// Line-based fault injection: `error N`, `warn N`, `delay MS`, `mute on|off`,
    /// `stall on|off`, `drop`, `status`.
    #[arg(long)]
    pub control_port: Option<u16>,
    /// GET_VERSION reply.
    #[arg(long, default_value = "6,6,XS1305,AC1303,v2.5.0")]
    pub version_string: String,
    /// Run the simulator's threads on SCHED_FIFO (root), for benchmarks on a busy machine.
    #[arg(long)]
    pub realtime: bool,
}

pub fn run_sim(a: &XarmSimArgs) -> Result<()> {
    let cfg = SimConfig {
        host: a.host.clone(),
        port: a.port,
        realtime_port: Some(a.realtime_port),
        real_port: Some(a.real_port),
        normal_port: Some(a.normal_port),
        rich_port: Some(a.rich_port),
        control_port: a.control_port,
        version: a.version_string.clone(),
        realtime: a.realtime,
        ..SimConfig::default()
    };
    crate::robots::xarm::run_simulator(cfg)
}

/// How to reach an xArm6 and the limits to hold it to: the flags `unimem xarm` and
/// `unimem deploy --robot xarm6` share, under the same names.
#[derive(Debug, Clone, clap::Args)]
pub struct XarmConnArgs {
    /// xArm controller address (or the simulator's, `unimem xarm-sim`).
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    /// Command port.
    #[arg(long, default_value_t = 502)]
    pub port: u16,
    /// Report port followed by the driver: 30003 (real, 100 Hz), 30000 (real-time, 250 Hz),
    /// 30001 (normal) or 30002 (rich); the frame layout follows the port.
    #[arg(long, default_value_t = 30003)]
    pub report_port: u16,
    /// Safety limits (workspace box, speeds, watchdog, home pose).
    #[arg(long, value_name = "FILE", default_value = "configs/robots/xarm6.yaml")]
    pub safety: PathBuf,
}

/// `unimem xarm --host H <command>`.
#[derive(Debug, Clone, clap::Args)]
pub struct XarmArgs {
    #[command(flatten)]
    pub conn: XarmConnArgs,
    #[command(subcommand)]
    pub command: XarmCommand,
}

#[derive(Debug, Clone, clap::Subcommand)]
pub enum XarmCommand {
    /// Version, state, mode, error/warning, pose and joints.
    Status,
    /// Start-up in position mode and a planned move to `home_pose` of the config.
    Home,
    /// E-stop (set_state 4 until the state reads 4).
    Estop,
    /// Stream a recorded episode's actions in servo mode at the recording's rate.
    Replay {
        /// LeRobot dataset root (needs the dataset loader wired in by the caller).
        #[arg(long, requires = "episode", conflicts_with = "actions")]
        dataset: Option<PathBuf>,
        #[arg(long)]
        episode: Option<usize>,
        /// Or a JSON file `{"fps": 20, "actions": [[x,y,z,roll,pitch,yaw,gripper], ...]}`
        /// (mm, rad, gripper 0 open .. 1 closed; 6-wide rows leave the gripper alone).
        #[arg(long)]
        actions: Option<PathBuf>,
        /// Override the recording's rate.
        #[arg(long)]
        fps: Option<f64>,
        #[arg(long, default_value_t = 40.0)]
        servo_hz: f64,
        #[arg(long)]
        max_steps: Option<usize>,
        /// Stream from a SCHED_FIFO thread (root).
        #[arg(long)]
        realtime: bool,
    },
    /// Round-trip latency and 40 Hz servo jitter of this driver, and of the Python SDK when
    /// `--python` points at an interpreter with xarm-python-sdk installed.
    Bench {
        #[arg(long, default_value_t = 1000)]
        n: usize,
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
        #[arg(long)]
        python: Option<PathBuf>,
        #[arg(long, default_value = "tests/py/sdk_bench.py")]
        script: PathBuf,
        /// Run both streaming loops on SCHED_FIFO (root).
        #[arg(long)]
        realtime: bool,
    },
}

/// Loads one episode's actions and its fps from a dataset; supplied by the caller so that
/// `robots` stays free of dataset code.
pub type EpisodeLoader<'a> = &'a dyn Fn(&Path, usize) -> Result<(Vec<ReplayAction>, f64)>;

#[derive(serde::Deserialize)]
struct ActionsFile {
    fps: f64,
    actions: Vec<Vec<f64>>,
}

/// Parses the `--actions` JSON file.
pub fn load_actions_file(path: &Path) -> Result<(Vec<ReplayAction>, f64)> {
    let s = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let f: ActionsFile =
        serde_json::from_str(&s).with_context(|| format!("parsing {}", path.display()))?;
    let mut out = Vec::with_capacity(f.actions.len());
    for (i, row) in f.actions.iter().enumerate() {
        if row.len() != 6 && row.len() != 7 {
            bail!(
                "{}: action {i} has {} values, need 6 or 7",
                path.display(),
                row.len()
            );
        }
        out.push(ReplayAction {
            pose: std::array::from_fn(|k| row[k]),
            gripper: row.get(6).copied(),
        });
    }
    Ok((out, f.fps))
}

fn connect(a: &XarmArgs, report: bool) -> Result<std::sync::Arc<XArmClient>> {
    connect_xarm(
        &a.conn.host,
        a.conn.port,
        report.then_some(a.conn.report_port),
    )
}

/// Connects to an xArm (or `unimem xarm-sim`) with the report stream on `report_port`.
pub fn connect_xarm(
    host: &str,
    port: u16,
    report_port: Option<u16>,
) -> Result<std::sync::Arc<XArmClient>> {
    let mut cfg = ClientConfig::new(host);
    cfg.port = port;
    let kind = match report_port.unwrap_or(30003) {
        30000 => ReportKind::RealTime,
        30001 => ReportKind::Normal,
        30002 => ReportKind::Rich,
        _ => ReportKind::Real,
    };
    cfg.report = report_port.map(|p| (kind, p));
    XArmClient::connect(&cfg).with_context(|| format!("connecting to the xArm at {host}:{port}"))
}

pub fn run(a: &XarmArgs, load_episode: Option<EpisodeLoader>) -> Result<()> {
    let mut o = super::stdout();
    match &a.command {
        XarmCommand::Status => {
            let c = connect(a, true)?;
            let v = c.version();
            writeln!(o, "version     {}", v.raw)?;
            writeln!(
                o,
                "state       {:?} ({})",
                c.get_state()?,
                c.get_state_raw()?
            )?;
            let (e, w) = c.get_err_warn()?;
            writeln!(
                o,
                "error/warn  {e} ({}) / {w} ({})",
                crate::robots::xarm::protocol::controller_error_meaning(e),
                crate::robots::xarm::protocol::controller_warn_meaning(w)
            )?;
            writeln!(o, "cmdnum      {}", c.get_cmdnum()?)?;
            writeln!(o, "pose        {:?}", c.get_position()?)?;
            writeln!(o, "joints      {:?}", c.get_joints()?)?;
            // Give the 100 Hz stream a moment to deliver its first frame.
            let until = std::time::Instant::now() + Duration::from_millis(300);
            while matches!(
                c.report(Duration::from_millis(500)),
                Err(crate::robots::xarm::XArmError::NoReportYet)
            ) && std::time::Instant::now() < until
            {
                std::thread::sleep(Duration::from_millis(10));
            }
            match c.report(Duration::from_millis(500)) {
                Ok(r) => writeln!(
                    o,
                    "report      mode {} state {} ({} frames)",
                    r.report.mode, r.report.state, r.frames
                )?,
                Err(e) => writeln!(o, "report      {e}")?,
            }
        }
        XarmCommand::Home => {
            let cfg = SafetyConfig::load(&a.conn.safety)?;
            let home = cfg.home_pose;
            let speed = cfg.home_speed;
            let arm = SafeArm::new(connect(a, true)?, Safety::new(cfg));
            arm.start(Mode::Position)?;
            let clamps = arm.move_line(home, speed, Some(Duration::from_secs(60)))?;
            writeln!(
                o,
                "home reached: {:?} (clamps: {clamps:?})",
                arm.client().get_position()?
            )?;
        }
        XarmCommand::Estop => {
            connect(a, false)?.emergency_stop()?;
            writeln!(o, "stopped (state 4)")?;
        }
        XarmCommand::Replay {
            dataset,
            episode,
            actions,
            fps,
            servo_hz,
            max_steps,
            realtime,
        } => {
            let (acts, rec_fps) = match (dataset, actions) {
                (Some(d), None) => {
                    let ep = episode.context("--episode is required with --dataset")?;
                    let Some(load) = load_episode else {
                        bail!("replay --dataset is not wired to a dataset loader in this build; use --actions FILE.json");
                    };
                    load(d, ep)
                        .with_context(|| format!("loading episode {ep} of {}", d.display()))?
                }
                (None, Some(f)) => load_actions_file(f)?,
                _ => bail!("replay needs --dataset DIR --episode N or --actions FILE"),
            };
            let cfg = SafetyConfig::load(&a.conn.safety)?;
            let arm = SafeArm::new(connect(a, true)?, Safety::new(cfg));
            let stop = arm.estop_handle();
            if *realtime {
                crate::robots::xarm::rt::set_realtime_priority(80).map_err(anyhow::Error::msg)?;
            }
            let opts = ReplayOptions {
                fps: fps.unwrap_or(rec_fps),
                servo_hz: *servo_hz,
                max_steps: *max_steps,
                ..Default::default()
            };
            match replay::replay(&arm, &acts, &opts) {
                Ok(s) => writeln!(
                    o,
                    "replayed {} frames, {} servo commands ({} clamped), schedule jitter p50 {:.0} us p99 {:.0} us",
                    s.frames, s.servo_commands, s.clamped_commands, s.jitter_p50_us, s.jitter_p99_us
                )?,
                Err(e) => {
                    let _ = stop.trigger();
                    return Err(e).context("replay failed; the arm was stopped");
                }
            }
        }
        XarmCommand::Bench {
            n,
            seconds,
            python,
            script,
            realtime,
        } => {
            if *realtime {
                crate::robots::xarm::rt::set_realtime_priority(80).map_err(anyhow::Error::msg)?;
            }
            let c = connect(a, false)?;
            let r = bench::run(&c, *n, 40.0, *seconds)?;
            c.close();
            let show = |who: &str, what: &str, p: &bench::Percentiles| {
                format!(
                    "{who:<8} {what:<22} n={:<6} p50 {:>8.1} us  p99 {:>8.1} us  max {:>8.1} us",
                    p.n, p.p50_us, p.p99_us, p.max_us
                )
            };
            writeln!(o, "{}", show("rust", "rtt get_position", &r.rtt))?;
            writeln!(o, "{}", show("rust", "servo 40Hz jitter", &r.servo_jitter))?;
            writeln!(
                o,
                "{}",
                show("rust", "servo period error", &r.servo_period_error)
            )?;
            if let Some(py) = python {
                let out = std::process::Command::new(py)
                    .arg(script)
                    .args([
                        a.conn.host.as_str(),
                        &n.to_string(),
                        &seconds.to_string(),
                        if *realtime { "rt" } else { "" },
                    ])
                    .output()
                    .with_context(|| format!("running {} {}", py.display(), script.display()))?;
                if !out.status.success() {
                    bail!(
                        "python bench failed: {}",
                        String::from_utf8_lossy(&out.stderr)
                    );
                }
                let text = String::from_utf8_lossy(&out.stdout);
                let line = text
                    .lines()
                    .rev()
                    .find(|l| l.starts_with('{'))
                    .context("python bench printed no JSON line")?;
                let v: serde_json::Value =
                    serde_json::from_str(line).context("parsing the python bench JSON")?;
                for (key, what) in [
                    ("rtt", "rtt get_position"),
                    ("servo_jitter", "servo 40Hz jitter"),
                    ("servo_period_error", "servo period error"),
                ] {
                    let p: bench::Percentiles = bench::Percentiles {
                        n: v[key]["n"].as_u64().unwrap_or(0) as usize,
                        p50_us: v[key]["p50_us"].as_f64().unwrap_or(f64::NAN),
                        p99_us: v[key]["p99_us"].as_f64().unwrap_or(f64::NAN),
                        max_us: v[key]["max_us"].as_f64().unwrap_or(f64::NAN),
                    };
                    writeln!(o, "{}", show("python", what, &p))?;
                }
            }
        }
    }
    Ok(())
}

/// Reads an episode's `action` column (x, y, z mm, roll, pitch, yaw degrees, gripper) for replay.
pub fn load_xarm_episode(root: &Path, episode: usize) -> Result<(Vec<ReplayAction>, f64)> {
    let ds = crate::dataset::Dataset::open(root)?;
    let ep = ds.read_episode_columns(episode, Some(&["action"]))?;
    let (dim, v) = ep.numeric("action")?;
    anyhow::ensure!(dim >= 6, "{}: episode {episode}: `action` has {dim} values a frame; replay needs x,y,z (mm), roll,pitch,yaw (deg)[, gripper]", root.display());
    let acts = v
        .chunks_exact(dim)
        .map(|a| ReplayAction {
            pose: [
                a[0],
                a[1],
                a[2],
                a[3].to_radians(),
                a[4].to_radians(),
                a[5].to_radians(),
            ],
            gripper: (dim > 6).then(|| a[6]),
        })
        .collect();
    Ok((acts, ds.meta.info.fps))
}
