//! Decodes, resizes and batches samples on a rayon pool, with a decoded-frame cache and a
//! bounded prefetch thread. Batches depend only on (dataset, config, seed, batch number): the
//! thread count, the cache and the prefetch depth change speed, never bytes.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use anyhow::{anyhow, Context, Result};
use rayon::prelude::*;

use super::build::{plan_draw, SamplePlan};
use super::config::{Resize, SamplesConfig};
use super::index::SampleIndex;
use crate::dataset::image;
use crate::dataset::video::{RgbFrame, VideoReader};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct FrameKey {
    pub camera: usize,
    pub episode: usize,
    pub frame: usize,
}

/// A decoded frame at the video's own size, RGB24 packed.
#[derive(Debug, Clone, PartialEq)]
pub struct Native {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

/// Least-recently-used cache of decoded frames at their native size (small next to 224×224
/// output for low-resolution cameras), bounded in bytes.
#[derive(Debug, Default)]
pub struct FrameCache {
    budget: usize,
    bytes: usize,
    tick: u64,
    map: HashMap<FrameKey, (Arc<Native>, u64)>,
    lru: BTreeMap<u64, FrameKey>,
}

impl FrameCache {
    pub fn new(budget_bytes: usize) -> FrameCache {
        FrameCache {
            budget: budget_bytes,
            ..Default::default()
        }
    }
    pub fn get(&mut self, k: &FrameKey) -> Option<Arc<Native>> {
        self.tick += 1;
        let tick = self.tick;
        let (v, t) = self.map.get_mut(k)?;
        self.lru.remove(t);
        *t = tick;
        self.lru.insert(tick, *k);
        Some(v.clone())
    }
    pub fn insert(&mut self, k: FrameKey, v: Arc<Native>) {
        if v.data.len() > self.budget || self.map.contains_key(&k) {
            return;
        }
        self.tick += 1;
        self.bytes += v.data.len();
        self.map.insert(k, (v, self.tick));
        self.lru.insert(self.tick, k);
        while self.bytes > self.budget {
            let Some((_, old)) = self.lru.pop_first() else {
                break;
            };
            if let Some((v, _)) = self.map.remove(&old) {
                self.bytes -= v.data.len();
            }
        }
    }
    pub fn bytes(&self) -> usize {
        self.bytes
    }
    pub fn len(&self) -> usize {
        self.map.len()
    }
    pub fn is_empty(&self) -> bool {
        self.map.is_empty()
    }
}

/// A batch of samples; images are u8 RGB, `[sample][camera][slot][height][width][3]`.
#[derive(Debug, Clone)]
pub struct Batch {
    pub number: u64,
    pub plans: Vec<SamplePlan>,
    pub cameras: usize,
    pub slots: usize,
    pub width: u32,
    pub height: u32,
    pub images: Vec<u8>,
    /// Frames replaced by black under `skip_bad_frames`.
    pub skipped_frames: usize,
    /// Where `images` goes back to when the batch is dropped.
    recycle: Option<Arc<Buffers>>,
}

impl Drop for Batch {
    fn drop(&mut self) {
        if let Some(b) = self.recycle.take() {
            b.give(std::mem::take(&mut self.images));
        }
    }
}

/// Image buffers of dropped batches, for the next batches to write into. A fresh buffer per
/// batch (~50 MB at batch 44, two cameras, four frames) is memory the kernel maps and zeroes
/// page by page: ~13,000 page faults a batch, a third of `unimem samples --bench`'s time.
#[derive(Debug, Default)]
struct Buffers(Mutex<Vec<Vec<u8>>>);

impl Buffers {
    /// Kept at most: the batches in flight (prefetched, being prepared) come back in turn.
    const KEEP: usize = 4;

    /// A buffer of `len` bytes whose contents are not defined: the caller writes every byte.
    fn take(&self, len: usize) -> Vec<u8> {
        let reused = self.0.lock().ok().and_then(|mut v| v.pop());
        let mut b = reused.unwrap_or_default();
        b.truncate(len);
        b.resize(len, 0);
        b
    }

    fn give(&self, b: Vec<u8>) {
        if let Ok(mut v) = self.0.lock() {
            if v.len() < Self::KEEP && b.capacity() > 0 {
                v.push(b);
            }
        }
    }
}

impl Batch {
    pub fn frame_bytes(&self) -> usize {
        self.width as usize * self.height as usize * 3
    }
    pub fn image(&self, sample: usize, camera: usize, slot: usize) -> &[u8] {
        let fb = self.frame_bytes();
        let i = ((sample * self.cameras + camera) * self.slots + slot) * fb;
        &self.images[i..i + fb]
    }
}

#[derive(Debug, Default)]
pub struct LoaderStats {
    pub decoded: AtomicU64,
    pub cache_hits: AtomicU64,
    pub skipped: AtomicU64,
    pub samples: AtomicU64,
}

/// Frames of one (camera, episode) group and how many were replaced by black.
type Decoded = (Vec<(FrameKey, Arc<Native>)>, usize);

/// Most readers kept open at once (each holds a demuxer and a decoder).
const MAX_OPEN_READERS: usize = 64;

pub struct Loader {
    pub index: Arc<SampleIndex>,
    pub cfg: SamplesConfig,
    pool: rayon::ThreadPool,
    /// Decoded frames at the video's size.
    cache: Mutex<FrameCache>,
    /// The same frames resized to fit the output (resizing costs about as much as decoding).
    resized: Mutex<FrameCache>,
    readers: Mutex<HashMap<PathBuf, Vec<VideoReader>>>,
    buffers: Arc<Buffers>,
    /// Opened on the first image-column camera (PNG frames are read from the episode's parquet).
    dataset: Mutex<Option<Arc<crate::dataset::Dataset>>>,
    skip_bad_frames: bool,
    pub stats: LoaderStats,
}

impl Loader {
    /// `threads` 0 takes `cfg.loader.threads`, and 0 there one per core.
    pub fn new(
        index: Arc<SampleIndex>,
        cfg: SamplesConfig,
        threads: usize,
        skip_bad_frames: bool,
    ) -> Result<Loader> {
        let n = if threads > 0 {
            threads
        } else {
            cfg.loader.threads
        };
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .thread_name(|i| format!("unimem-samples-{i}"))
            .build()
            .context("building the samples thread pool")?;
        let budget = cfg.loader.cache_mib.saturating_mul(1 << 20);
        let resized_budget = cfg.loader.resized_cache_mib.saturating_mul(1 << 20);
        Ok(Loader {
            index,
            cfg,
            pool,
            cache: Mutex::new(FrameCache::new(budget)),
            resized: Mutex::new(FrameCache::new(resized_budget)),
            readers: Mutex::new(HashMap::new()),
            buffers: Arc::new(Buffers::default()),
            dataset: Mutex::new(None),
            skip_bad_frames,
            stats: LoaderStats::default(),
        })
    }

    pub fn threads(&self) -> usize {
        self.pool.current_num_threads()
    }

    /// Bytes held by the (native, resized) frame caches.
    pub fn cache_bytes(&self) -> (usize, usize) {
        (
            self.cache.lock().map(|c| c.bytes()).unwrap_or(0),
            self.resized.lock().map(|c| c.bytes()).unwrap_or(0),
        )
    }

    /// Bytes of one batch's images.
    pub fn batch_bytes(&self) -> usize {
        let [w, h] = self.cfg.image_size;
        self.cfg.loader.batch_size
            * self.index.cameras.len()
            * self.cfg.frames_per_camera()
            * (w * h * 3) as usize
    }

    /// Batch `number`: draws `number*B .. (number+1)*B` of the sampler.
    pub fn batch(&self, number: u64) -> Result<Batch> {
        let b = self.cfg.loader.batch_size as u64;
        let plans: Vec<SamplePlan> = (number * b..(number + 1) * b)
            .map(|d| plan_draw(&self.index, &self.cfg, d))
            .collect();
        let mut batch = self.load(plans)?;
        batch.number = number;
        Ok(batch)
    }

    /// Decodes the frames of `plans` (caches first), resizes each distinct frame once and stacks them.
    pub fn load(&self, plans: Vec<SamplePlan>) -> Result<Batch> {
        let [w, h] = self.cfg.image_size;
        let fb = (w * h * 3) as usize;
        let ncam = self.index.cameras.len();
        let slots = plans
            .first()
            .map(|p| p.slots.first().map_or(0, Vec::len))
            .unwrap_or(0);
        // Frames this batch needs, resized; kept here so that eviction cannot lose them mid-batch.
        let mut ready: HashMap<FrameKey, Arc<Native>> = HashMap::new();
        let mut native: Vec<(FrameKey, Arc<Native>)> = Vec::new();
        let mut missing: BTreeMap<(usize, usize), Vec<usize>> = BTreeMap::new();
        {
            let mut resized = self
                .resized
                .lock()
                .map_err(|_| anyhow!("frame cache lock poisoned"))?;
            let mut cache = self
                .cache
                .lock()
                .map_err(|_| anyhow!("frame cache lock poisoned"))?;
            let mut seen = std::collections::HashSet::new();
            for p in &plans {
                for (c, s) in p.slots.iter().enumerate() {
                    for f in s.iter().filter_map(|s| s.source()) {
                        let k = FrameKey {
                            camera: c,
                            episode: p.episode,
                            frame: f,
                        };
                        if !seen.insert(k) {
                            continue;
                        }
                        if let Some(v) = resized.get(&k) {
                            self.stats.cache_hits.fetch_add(1, Ordering::Relaxed);
                            ready.insert(k, v);
                        } else if let Some(v) = cache.get(&k) {
                            self.stats.cache_hits.fetch_add(1, Ordering::Relaxed);
                            native.push((k, v));
                        } else {
                            missing.entry((c, p.episode)).or_default().push(f);
                        }
                    }
                }
            }
        }
        let groups: Vec<((usize, usize), Vec<usize>)> = missing
            .into_iter()
            .map(|(k, mut v)| {
                v.sort_unstable();
                (k, v)
            })
            .collect();
        let decoded: Vec<Result<Decoded>> = self.pool.install(|| {
            groups
                .par_iter()
                .map(|((c, e), frames)| self.decode_group(*c, *e, frames))
                .collect()
        });
        let mut skipped = 0;
        {
            let mut cache = self
                .cache
                .lock()
                .map_err(|_| anyhow!("frame cache lock poisoned"))?;
            for r in decoded {
                let (frames, sk) = r?;
                skipped += sk;
                for (k, v) in frames {
                    cache.insert(k, v.clone());
                    native.push((k, v));
                }
            }
        }
        let resize = self.cfg.resize;
        let scaled: Vec<(FrameKey, Arc<Native>)> = self.pool.install(|| {
            native
                .par_iter()
                .map(|(k, src)| {
                    let (fw, fh) = fit(src.width, src.height, w, h, resize);
                    let r = scale(src, fw, fh).with_context(|| {
                        format!(
                            "episode {}, camera {}, frame {}: resizing",
                            k.episode, self.index.cameras[k.camera], k.frame
                        )
                    })?;
                    Ok((*k, r))
                })
                .collect::<Result<Vec<_>>>()
        })?;
        {
            let mut resized = self
                .resized
                .lock()
                .map_err(|_| anyhow!("frame cache lock poisoned"))?;
            for (k, v) in scaled {
                resized.insert(k, v.clone());
                ready.insert(k, v);
            }
        }
        let per_sample = ncam * slots * fb;
        // A reused buffer holds an older batch: every slot is written, black where it has no
        // frame, so that the bytes depend on this batch alone.
        let mut images = self.buffers.take(plans.len() * per_sample);
        self.pool.install(|| {
            images
                .par_chunks_mut(per_sample.max(1))
                .zip(plans.par_iter())
                .for_each(|(out, p)| {
                    for (i, dst) in out.chunks_exact_mut(fb.max(1)).enumerate() {
                        let (c, j) = (i / slots, i % slots);
                        let source = p.slots.get(c).and_then(|s| s.get(j)?.source());
                        let Some(f) = source else {
                            dst.fill(0);
                            continue;
                        };
                        let k = FrameKey {
                            camera: c,
                            episode: p.episode,
                            frame: f,
                        };
                        place(&ready[&k], dst, w, h);
                        if let Some(&[dx, dy]) = p.shift.get(c) {
                            image::shift_in_place(dst, w, h, dx, dy);
                        }
                    }
                })
        });
        self.stats
            .samples
            .fetch_add(plans.len() as u64, Ordering::Relaxed);
        Ok(Batch {
            number: 0,
            plans,
            cameras: ncam,
            slots,
            width: w,
            height: h,
            images,
            skipped_frames: skipped,
            recycle: Some(self.buffers.clone()),
        })
    }

    fn take_reader(&self, path: &PathBuf) -> Result<VideoReader> {
        if let Some(r) = self
            .readers
            .lock()
            .ok()
            .and_then(|mut m| m.get_mut(path).and_then(Vec::pop))
        {
            return Ok(r);
        }
        VideoReader::open(path)
    }

    fn give_reader(&self, r: VideoReader) {
        if let Ok(mut m) = self.readers.lock() {
            let open: usize = m.values().map(Vec::len).sum();
            if open < MAX_OPEN_READERS {
                m.entry(r.path().to_path_buf()).or_default().push(r);
            }
        }
    }

    /// Decodes ascending `frames` of one camera of one episode in one forward pass.
    fn decode_group(&self, camera: usize, episode: usize, frames: &[usize]) -> Result<Decoded> {
        let ep = &self.index.episodes[episode];
        let Some(seg) = &ep.videos[camera] else {
            return self.decode_images(camera, episode, frames);
        };
        let cam = &self.index.cameras[camera];
        let path = self.index.root.join(&seg.path);
        let ts: Vec<f64> = frames
            .iter()
            .map(|&f| seg.from_timestamp + ep.timestamps[f])
            .collect();
        let mut reader = self
            .take_reader(&path)
            .with_context(|| format!("episode {episode}, camera {cam}"))?;
        let (nw, nh) = (reader.info().width, reader.info().height);
        let tol = self.cfg.tolerance_s;
        let mut out: Vec<(FrameKey, Arc<Native>)> = Vec::with_capacity(frames.len());
        let key = |f: usize| FrameKey {
            camera,
            episode,
            frame: f,
        };
        let native = |fr: RgbFrame| {
            Arc::new(Native {
                width: fr.width,
                height: fr.height,
                data: fr.data,
            })
        };
        // Seek when decoding from the keyframe before a target is cheaper than decoding through
        // from the previous target (short-GOP files), else decode on (long-GOP files).
        let fps = self.index.fps;
        let kf = reader.keyframe_times().to_vec();
        let seek_better = |p: f64, t: f64| {
            let k = kf.partition_point(|&k| k <= t);
            k > 0 && kf[k - 1] > p && (t - kf[k - 1]) * fps + 2.0 < (t - p) * fps
        };
        let mut res = Ok(());
        let mut i = 0;
        while i < frames.len() {
            let mut j = i + 1;
            while j < frames.len() && !seek_better(ts[j - 1], ts[j]) {
                j += 1;
            }
            // The run's first frame always seeks: a pooled reader may sit anywhere.
            res = reader
                .frame_at(ts[i], tol, None)
                .map(|fr| out.push((key(frames[i]), native(fr))))
                .and_then(|()| {
                    let base = i + 1;
                    reader.frames_at(&ts[base..j], tol, None, |k, fr| {
                        out.push((key(frames[base + k]), native(fr)));
                        Ok(())
                    })
                });
            if res.is_err() {
                break;
            }
            i = j;
        }
        let mut skipped = 0;
        if let Err(e) = res {
            let done = out.len();
            if !self.skip_bad_frames {
                // The reader is mid-stream after an error; drop it.
                return Err(e.context(format!(
                    "episode {episode}, camera {cam}: cannot decode frame {} at timestamp {:.4}s (use --skip-bad-frames to replace bad frames with black and count them)",
                    frames[done], ts[done]
                )));
            }
            for i in done..frames.len() {
                match reader.frame_at(ts[i], tol, None) {
                    Ok(fr) => out.push((key(frames[i]), native(fr))),
                    Err(_) => {
                        skipped += 1;
                        out.push((
                            key(frames[i]),
                            Arc::new(Native {
                                width: nw,
                                height: nh,
                                data: vec![0u8; (nw * nh * 3) as usize],
                            }),
                        ));
                    }
                }
            }
        }
        self.count_decoded(frames.len(), skipped);
        self.give_reader(reader);
        Ok((out, skipped))
    }

    /// `frames` of an image-column camera: the episode's PNG column, decoded row by row.
    fn decode_images(&self, camera: usize, episode: usize, frames: &[usize]) -> Result<Decoded> {
        let cam = &self.index.cameras[camera];
        let ds = {
            let mut g = self
                .dataset
                .lock()
                .map_err(|_| anyhow!("dataset lock poisoned"))?;
            match &*g {
                Some(d) => d.clone(),
                None => {
                    let d = Arc::new(crate::dataset::Dataset::open(&self.index.root)?);
                    *g = Some(d.clone());
                    d
                }
            }
        };
        let ep = ds
            .read_episode_columns(episode, Some(&[cam.as_str()]))
            .with_context(|| format!("episode {episode}, camera {cam}"))?;
        let mut out = Vec::with_capacity(frames.len());
        let mut skipped = 0;
        let mut size = None;
        for &f in frames {
            let frame = match ep.image_rgb(cam, f) {
                Ok((width, height, data)) => {
                    size = Some((width, height));
                    Native {
                        width,
                        height,
                        data,
                    }
                }
                Err(e) if !self.skip_bad_frames => {
                    return Err(e.context(
                        "use --skip-bad-frames to replace bad frames with black and count them",
                    ))
                }
                Err(_) => {
                    skipped += 1;
                    let (w, h) = size.unwrap_or(self.index.camera_sizes[camera]);
                    Native {
                        width: w,
                        height: h,
                        data: vec![0u8; (w * h * 3) as usize],
                    }
                }
            };
            let key = FrameKey {
                camera,
                episode,
                frame: f,
            };
            out.push((key, Arc::new(frame)));
        }
        self.count_decoded(frames.len(), skipped);
        Ok((out, skipped))
    }

    /// The loader's counters after decoding `n` frames, `skipped` of them replaced by black.
    fn count_decoded(&self, n: usize, skipped: usize) {
        self.stats
            .skipped
            .fetch_add(skipped as u64, Ordering::Relaxed);
        self.stats.decoded.fetch_add(n as u64, Ordering::Relaxed);
    }

    /// An endless stream of batches from `first`, decoded up to `cfg.loader.prefetch` ahead on a
    /// background thread. Dropping the stream stops and joins that thread.
    pub fn stream(self: &Arc<Self>, first: u64) -> Stream {
        let (tx, rx) = sync_channel(self.cfg.loader.prefetch.max(1));
        let stop = Arc::new(AtomicBool::new(false));
        let (me, st) = (self.clone(), stop.clone());
        let handle = std::thread::Builder::new()
            .name("unimem-prefetch".into())
            .spawn(move || {
                let mut b = first;
                while !st.load(Ordering::Relaxed) {
                    let r = me.batch(b);
                    let failed = r.is_err();
                    if tx.send(r).is_err() || failed {
                        break;
                    }
                    b += 1;
                }
            })
            .expect("spawning the prefetch thread");
        Stream {
            rx: Some(rx),
            stop,
            handle: Some(handle),
        }
    }
}

/// Size to resize to: the whole target (stretch) or the aspect-preserving fit (letterbox), the
/// latter exactly as the runtime computes it for served frames ([`image::fit_size`]).
pub fn fit(w: u32, h: u32, tw: u32, th: u32, resize: Resize) -> (u32, u32) {
    match resize {
        Resize::Stretch => (tw, th),
        Resize::Letterbox => image::fit_size(w, h, tw, th),
    }
}

/// Bilinear resize of `src` to `fw`×`fh`: the runtime's resample ([`image::resize_bilinear`],
/// Pillow's BILINEAR as openpi clients use it), so training sees the pixels serving will.
fn scale(src: &Native, fw: u32, fh: u32) -> Result<Arc<Native>> {
    if (src.width, src.height) == (fw, fh) {
        return Ok(Arc::new(src.clone()));
    }
    Ok(Arc::new(Native {
        width: fw,
        height: fh,
        data: image::resize_bilinear(&src.data, src.width, src.height, fw, fh)?,
    }))
}

/// Centres `img` on the black `tw`×`th` canvas `dst`.
fn place(img: &Native, dst: &mut [u8], tw: u32, th: u32) {
    image::pad_into(&img.data, img.width, img.height, dst, tw, th);
}

/// Endless batches from a background thread; iteration ends only after an error batch.
pub struct Stream {
    rx: Option<Receiver<Result<Batch>>>,
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<()>>,
}

impl Iterator for Stream {
    type Item = Result<Batch>;
    fn next(&mut self) -> Option<Result<Batch>> {
        self.rx.as_ref()?.recv().ok()
    }
}

impl Stream {
    /// Stops the producer and waits for it; also done on drop.
    pub fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Dropping the receiver unblocks a producer waiting on a full channel.
        self.rx = None;
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

impl Drop for Stream {
    fn drop(&mut self) {
        self.shutdown();
    }
}
