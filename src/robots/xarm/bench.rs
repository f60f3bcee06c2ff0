//! Loopback measurements: command round-trip latency and servo-stream jitter.
//! Numbers come from `unimem xarm bench`, never from tests.

use std::thread;
use std::time::{Duration, Instant};

use super::client::{XArmClient, XResult};
use super::protocol::Mode;

#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Percentiles {
    pub n: usize,
    pub p50_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
}

impl Percentiles {
    pub fn of(mut v: Vec<f64>) -> Percentiles {
        if v.is_empty() {
            return Percentiles::default();
        }
        v.sort_by(f64::total_cmp);
        let at = |q: f64| v[(((v.len() - 1) as f64) * q).round() as usize];
        Percentiles {
            n: v.len(),
            p50_us: at(0.5),
            p99_us: at(0.99),
            max_us: v[v.len() - 1],
        }
    }
}

#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct BenchReport {
    /// get_position round trip.
    pub rtt: Percentiles,
    /// |actual - scheduled| send time of each servo_cartesian in a 40 Hz stream.
    pub servo_jitter: Percentiles,
    /// Interval between consecutive servo sends minus the nominal period, absolute.
    pub servo_period_error: Percentiles,
}

/// Runs `n` get_position round trips, then streams servo_cartesian at `hz` for `seconds`
/// (a slow 20 mm sweep in x). Puts the arm in servo mode first.
pub fn run(client: &XArmClient, n: usize, hz: f64, seconds: f64) -> XResult<BenchReport> {
    let mut rtt = Vec::with_capacity(n);
    for _ in 0..n {
        let t = Instant::now();
        client.get_position()?;
        rtt.push(t.elapsed().as_secs_f64() * 1e6);
    }
    client.startup(Mode::Servo)?;
    let start = client.get_position()?;
    let period = Duration::from_secs_f64(1.0 / hz);
    let count = (seconds * hz).round() as u32;
    let mut jitter = Vec::with_capacity(count as usize);
    let mut intervals = Vec::with_capacity(count as usize);
    let t0 = Instant::now() + period;
    let mut last: Option<Instant> = None;
    for k in 0..count {
        let due = t0 + period * k;
        // Sleep to just before the deadline, then spin: sleep alone overshoots by ~50-100 us.
        loop {
            let now = Instant::now();
            if now >= due {
                break;
            }
            let left = due - now;
            if left > Duration::from_micros(300) {
                thread::sleep(left - Duration::from_micros(200));
            } else {
                std::hint::spin_loop();
            }
        }
        let sent = Instant::now();
        let mut p = start;
        p[0] += 20.0 * (k as f64 / count.max(1) as f64);
        client.servo_cartesian(p, 100.0, 1000.0)?;
        jitter.push(sent.saturating_duration_since(due).as_secs_f64() * 1e6);
        if let Some(l) = last {
            intervals.push(((sent - l).as_secs_f64() - period.as_secs_f64()).abs() * 1e6);
        }
        last = Some(sent);
    }
    Ok(BenchReport {
        rtt: Percentiles::of(rtt),
        servo_jitter: Percentiles::of(jitter),
        servo_period_error: Percentiles::of(intervals),
    })
}
