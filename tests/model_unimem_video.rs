//! Keyframe video encoder and its exact hidden-state cache (tiny SigLIP, CPU, flex).

use burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use unimem::model::cache::{KeyframeCache, SlideMode};
use unimem::model::pi05::{Pi05, Pi05Config};
use unimem::model::siglip::Siglip;
use unimem::model::video::{encode_video, TemporalAttn, TemporalPe, VideoConfig};

fn frames(n: usize, count: usize, size: usize, seed: u64, d: &Device) -> Vec<Tensor<4>> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..count)
        .map(|_| {
            let v: Vec<f32> = (0..n * 3 * size * size)
                .map(|_| rng.random_range(-1.0f32..1.0))
                .collect();
            Tensor::from_data(TensorData::new(v, [n, 3, size, size]), d)
        })
        .collect()
}

fn model(depth: usize, d: &Device) -> Pi05 {
    let mut cfg = Pi05Config::tiny();
    cfg.siglip.depth = depth;
    Pi05::random(&cfg, 17, d).unwrap()
}

fn clip(fs: &[Tensor<4>]) -> Tensor<5> {
    Tensor::cat(
        fs.iter().map(|f| f.clone().unsqueeze_dim::<5>(1)).collect(),
        1,
    )
}

fn diff(a: Tensor<3>, b: Tensor<3>) -> f32 {
    assert_eq!(a.dims(), b.dims());
    (a - b).abs().max().into_scalar::<f32>()
}

fn full(s: &Siglip, cfg: &VideoConfig, fs: &[Tensor<4>]) -> Tensor<3> {
    encode_video(s, cfg, clip(fs)).unwrap()
}

#[test]
fn one_frame_is_plain_siglip() {
    let d = Device::flex();
    let m = model(4, &d);
    let f = frames(3, 1, 28, 1, &d);
    let plain = m.siglip.encode(f[0].clone());
    for pe in [TemporalPe::RelativeKv, TemporalPe::ResidualAbsolute] {
        let cfg = VideoConfig {
            temporal_layers: vec![0, 1, 3],
            pe,
            attn: TemporalAttn::Delta,
            pe_base: 10_000.0,
        };
        let e = diff(full(&m.siglip, &cfg, &f), plain.clone());
        assert!(e < 1e-6, "{pe:?}: {e}");
    }
    // the reference's plain temporal attention writes out(v) even for a lone frame
    let reference = VideoConfig {
        temporal_layers: vec![0, 1, 3],
        ..VideoConfig::reference(4)
    };
    assert!(diff(full(&m.siglip, &reference, &f), plain.clone()) > 1e-3);
    // no temporal layers: any T gives the current frame's plain encoding
    let none = VideoConfig {
        temporal_layers: vec![],
        ..VideoConfig::unimem(4)
    };
    let f3 = frames(3, 3, 28, 2, &d);
    assert!(diff(full(&m.siglip, &none, &f3), m.siglip.encode(f3[2].clone())) < 1e-6);
    assert_eq!(
        VideoConfig::unimem(27).temporal_layers,
        vec![3, 7, 11, 15, 19, 23]
    );
}

/// Cache vs full re-encode while adding keyframes, sliding, and resetting.
fn check_cache(layers: Vec<usize>, attn: TemporalAttn) {
    let d = Device::flex();
    let m = model(6, &d);
    let s = &m.siglip;
    let cfg = VideoConfig {
        temporal_layers: layers.clone(),
        pe: TemporalPe::RelativeKv,
        attn,
        pe_base: 10_000.0,
    };
    let f = frames(4, 8, 28, 3, &d); // 4 streams = 2 samples x 2 cameras
    let mut cache = KeyframeCache::new(cfg.clone(), 3, SlideMode::Recompute, 6).unwrap();
    let mut kept: Vec<Tensor<4>> = Vec::new();
    let tol = 1e-5;
    // fill: f0..f2 become keyframes, each checked as the current frame first
    for fi in f.iter().take(3) {
        let enc = cache.encode(s, fi.clone()).unwrap();
        let mut set = kept.clone();
        set.push(fi.clone());
        let e = diff(enc.tower.clone(), full(s, &cfg, &set));
        assert!(
            e < tol,
            "{layers:?} {attn:?}: {} keyframes: {e}",
            kept.len()
        );
        cache.add_keyframe(&enc).unwrap();
        kept.push(fi.clone());
    }
    // full: adding more is refused; the current frame sees all three
    let enc = cache.encode(s, f[3].clone()).unwrap();
    assert!(cache.add_keyframe(&enc).is_err());
    let e = diff(
        enc.tower,
        full(
            s,
            &cfg,
            &[f[0].clone(), f[1].clone(), f[2].clone(), f[3].clone()],
        ),
    );
    assert!(e < tol, "{layers:?}: full cache: {e}");
    // slide twice: drop the oldest, then the current frame becomes the newest keyframe
    for (step, cur) in [(0usize, 3usize), (1, 4)] {
        cache.drop_oldest(s).unwrap();
        kept.remove(0);
        let enc = cache.encode(s, f[cur].clone()).unwrap();
        let mut set = kept.clone();
        set.push(f[cur].clone());
        let e = diff(enc.tower.clone(), full(s, &cfg, &set));
        assert!(e < tol, "{layers:?}: slide {step}: {e}");
        cache.add_keyframe(&enc).unwrap();
        kept.push(f[cur].clone());
    }
    let enc = cache.encode(s, f[5].clone()).unwrap();
    let mut set = kept.clone();
    set.push(f[5].clone());
    assert!(diff(enc.tower.clone(), full(s, &cfg, &set)) < tol);
    // a frame encoded before the cache changed cannot be committed
    cache.drop_oldest(s).unwrap();
    assert!(cache.add_keyframe(&enc).is_err());
    // reset: back to plain SigLIP
    cache.reset();
    assert!(cache.is_empty());
    let enc = cache.encode(s, f[6].clone()).unwrap();
    if attn == TemporalAttn::Delta {
        assert!(diff(enc.tower, s.encode(f[6].clone())) < 1e-6);
    } else {
        assert!(diff(enc.tower, full(s, &cfg, &[f[6].clone()])) < tol);
    }
}

#[test]
fn cache_equals_full_reencode_one_block() {
    check_cache(vec![3], TemporalAttn::Delta);
}

#[test]
fn cache_equals_full_reencode_two_blocks() {
    check_cache(vec![1, 4], TemporalAttn::Delta);
}

#[test]
fn cache_equals_full_reencode_four_blocks_plain_attention() {
    check_cache(vec![0, 2, 4, 5], TemporalAttn::Plain);
}

#[test]
fn cache_equals_full_reencode_every_layer() {
    check_cache(vec![0, 1, 2, 3, 4, 5], TemporalAttn::Delta);
}

#[test]
fn keep_mode_drifts_and_reference_pe_is_refused() {
    let d = Device::flex();
    let m = model(6, &d);
    let s = &m.siglip;
    let cfg = VideoConfig {
        temporal_layers: vec![1, 4],
        ..VideoConfig::unimem(6)
    };
    let f = frames(2, 4, 28, 9, &d);
    let mut cache = KeyframeCache::new(cfg.clone(), 2, SlideMode::Keep, 6).unwrap();
    for fi in f.iter().take(2) {
        let enc = cache.encode(s, fi.clone()).unwrap();
        cache.add_keyframe(&enc).unwrap();
    }
    cache.drop_oldest(s).unwrap();
    let enc = cache.encode(s, f[2].clone()).unwrap();
    // f1's states still hold f0's influence from the first block: not the re-encode of [f1, f2]
    let e = diff(enc.tower, full(s, &cfg, &[f[1].clone(), f[2].clone()]));
    assert!(
        e > 1e-4,
        "Keep should drift with two temporal blocks, got {e}"
    );
    assert!(KeyframeCache::new(VideoConfig::reference(6), 3, SlideMode::Recompute, 6).is_err());
    // no temporal layers: the cache is inert and every frame is plain SigLIP
    let mut none = KeyframeCache::new(
        VideoConfig {
            temporal_layers: vec![],
            ..VideoConfig::unimem(6)
        },
        2,
        SlideMode::Recompute,
        6,
    )
    .unwrap();
    let e = none.encode(s, f[0].clone()).unwrap();
    none.add_keyframe(&e).unwrap();
    let e = none.encode(s, f[1].clone()).unwrap();
    assert!(diff(e.tower, s.encode(f[1].clone())) < 1e-6);
    none.drop_oldest(s).unwrap();
    // a different stream count than the cached keyframes is an error, not a panic
    let e = cache.encode(s, f[3].clone()).unwrap();
    cache.add_keyframe(&e).unwrap();
    assert!(cache.encode(s, frames(3, 1, 28, 1, &d)[0].clone()).is_err());
    assert!(KeyframeCache::new(
        VideoConfig {
            temporal_layers: vec![7],
            ..VideoConfig::unimem(6)
        },
        3,
        SlideMode::Recompute,
        6
    )
    .is_err());
}

#[test]
fn cached_policy_step_equals_uncached() {
    use unimem::model::event_head::{EventHead, EventHeadConfig};
    use unimem::model::flow::sample_noise;
    use unimem::model::pi05::synthetic_inputs;
    use unimem::model::unimem::sample_with_events;
    use unimem::model::video::{prefix_from_tower, video_prefix};
    let d = Device::flex();
    let m = model(4, &d);
    let cfg = VideoConfig {
        temporal_layers: vec![1, 3],
        ..VideoConfig::unimem(4)
    };
    let head = EventHead::random(
        &EventHeadConfig {
            hidden: 16,
            ..EventHeadConfig::reference(m.cfg.gemma.width, 4)
        },
        2,
        &d,
    )
    .unwrap();
    let nc = m.cfg.num_cameras;
    let inp = synthetic_inputs(&m.cfg, 1, 4, &d).unwrap();
    let f = frames(nc, 3, 28, 12, &d); // 1 sample x 3 cameras per frame
    let mut cache = KeyframeCache::new(cfg.clone(), 4, SlideMode::Recompute, 4).unwrap();
    for fi in &f[..2] {
        let e = cache.encode(&m.siglip, fi.clone()).unwrap();
        cache.add_keyframe(&e).unwrap();
    }
    let e = cache.encode(&m.siglip, f[2].clone()).unwrap();
    let pc = prefix_from_tower(&m, e.tower, &inp).unwrap();
    // [B=1, cams, T, 3, H, W] from the per-frame [cams, 3, H, W] tensors
    let clip6 = clip(&f).unsqueeze_dim::<6>(0);
    let pu = video_prefix(&m, &cfg, clip6, &inp).unwrap();
    let noise = sample_noise(
        &mut rand_chacha::ChaCha8Rng::seed_from_u64(1),
        [1, m.cfg.action_horizon, m.cfg.expert.action_dim],
        &d,
    );
    let (ac, prc) = sample_with_events(&m, &head, &pc, noise.clone(), 3).unwrap();
    let (au, pru) = sample_with_events(&m, &head, &pu, noise, 3).unwrap();
    assert!(diff(ac, au) < 1e-4);
    assert!((prc - pru).abs().max().into_scalar::<f32>() < 1e-5);
}
