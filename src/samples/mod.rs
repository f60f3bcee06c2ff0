//! Training samples: what the model sees at frame t (current frames, keyframe memory H_t, History
//! M_t, event label e_t, state, action chunk, task), decisive-moment upweighting, ablation modes,
//! and a prefetching loader. See docs/samples.md.
//!
//! Depends on `dataset` and on `label` (for the event vocabulary of task files) only.

pub mod build;
pub mod config;
pub mod index;
pub mod loader;
pub mod sheet;

pub use build::{plan_at, plan_draw, SamplePlan, Slot};
pub use config::{ActionPad, DecisiveRange, LoaderConfig, Mode, Padding, Resize, SamplesConfig};
pub use index::{memory_at, windows_from_labels, EpisodeIndex, SampleIndex, Window};
pub use loader::{Batch, Loader, Stream};

/// Counter-based randomness: every value is a pure function of (seed, draw, stream), so the
/// samples do not depend on thread count or on the order in which they are built.
pub mod rng {
    fn splitmix(mut z: u64) -> u64 {
        z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    pub fn hash3(seed: u64, draw: u64, stream: u64) -> u64 {
        splitmix(splitmix(splitmix(seed) ^ draw) ^ stream.wrapping_mul(0xd6e8_feb8_6659_fd93))
    }

    /// Uniform in [0, 1) with 53 bits.
    pub fn unit_f64(seed: u64, draw: u64, stream: u64) -> f64 {
        (hash3(seed, draw, stream) >> 11) as f64 / (1u64 << 53) as f64
    }

    /// A sequential stream for the choices inside one sample.
    #[derive(Debug, Clone)]
    pub struct SampleRng {
        state: u64,
    }

    impl SampleRng {
        pub fn new(seed: u64, draw: u64) -> SampleRng {
            SampleRng {
                state: hash3(seed, draw, 1),
            }
        }
        pub fn next_u64(&mut self) -> u64 {
            self.state = self.state.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = self.state;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^ (z >> 31)
        }
        pub fn unit(&mut self) -> f64 {
            (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
        }
        /// Uniform in 0..n (n > 0), without modulo bias worth noticing (128-bit multiply).
        pub fn below(&mut self, n: usize) -> usize {
            ((self.next_u64() as u128 * n as u128) >> 64) as usize
        }
    }
}
