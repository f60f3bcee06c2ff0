//! `unimem export`: a training checkpoint merged into the bundle the runtime loads (the format is
//! `policy::bundle`'s).

use std::path::{Path, PathBuf};

use anyhow::Result;
use burn::module::Module;
use burn::tensor::Device;

use super::run::{trained_from_checkpoint, EVENT_THRESHOLD};
use crate::model::checkpoint::{weights_to_bytes, KeyLayout, StoreDtype};
use crate::model::lora::merge;
use crate::policy::bundle::{self, BundleParts, EventEntry, ModelFile, PolicyFile};

/// Writes the bundle of checkpoint `ckpt` (a checkpoint folder or a run folder) to `out`.
pub fn export(ckpt: &Path, out: &Path, overwrite: bool) -> Result<PathBuf> {
    let ckpt = super::checkpoint::resolve(ckpt)?;
    crate::util::atomic::check_output(out, overwrite)?;
    let device = Device::flex();
    let s = trained_from_checkpoint(&ckpt, &device.clone().autodiff())?;
    let net = s.net.valid();
    let pi05 = merge(net.pi05);
    let mut w = pi05.export()?;
    net.head.export(&mut w)?;
    let policy = PolicyFile {
        task: s.res.cfg.task.clone(),
        events: s
            .res
            .vocabulary
            .iter()
            .map(|(id, n, p)| EventEntry {
                id: *id,
                name: n.clone(),
                phrase: p.clone(),
            })
            .collect(),
        history: s.state.history.clone(),
        norm: s.state.norm.clone(),
        cameras: s.state.cameras.clone(),
        image_size: s.res.model.siglip.image_size,
        num_frames: s.res.samples.frames_per_camera(),
        mode: s.res.samples.mode,
        event_threshold: EVENT_THRESHOLD,
        state_dim: s.state.state_dim,
        action_dim: s.state.action_dim,
        action_horizon: s.res.model.action_horizon,
        fps: s.state.fps,
    };
    let model = ModelFile {
        pi05: s.res.model.clone(),
        video: s.res.video.clone(),
        event_head: s.res.head.clone(),
    };
    bundle::write(
        out,
        overwrite,
        &BundleParts {
            weights: weights_to_bytes(&w, KeyLayout::Openpi, StoreDtype::F32, None)?,
            model,
            tokenizer: &s.res.tokenizer,
            policy,
            source_checkpoint: ckpt.display().to_string(),
            step: s.step,
        },
    )?;
    Ok(out.to_path_buf())
}
