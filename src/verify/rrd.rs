//! Writes a recording as an .rrd whose bytes depend only on what was logged.
//!
//! The SDK stamps every row and chunk with a time-based id, and the blueprint's views and
//! containers with random UUIDs, so two runs of the same input differ everywhere. Here the
//! messages are collected in memory one episode at a time, renumbered in creation order (which is
//! the program's order, so "latest wins" keeps its meaning), and encoded into a temporary file
//! that is renamed over the destination on success. Sequential ids also compress far better than
//! clock-based ones under the format's LZ4 framing.

use std::collections::HashMap;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context as _, Result};
use rerun::external::arrow::array::RecordBatch;
use rerun::external::arrow::ipc::reader::StreamReader;
use rerun::external::arrow::ipc::writer::StreamWriter;
use rerun::external::re_build_info::CrateVersion;
use rerun::external::re_log_encoding::{Encoder, EncodingOptions};
use rerun::external::re_log_types::external::re_tuid::Tuid;
use rerun::external::re_log_types::{ArrowMsg, StoreId, StoreKind};
use rerun::log::{Chunk, ChunkBatcherConfig, ChunkId, LogMsg, RowId};
use rerun::sink::MemorySinkStorage;
use rerun::{RecordingStream, RecordingStreamBuilder};

use crate::util::atomic::AtomicFile;

/// Nanosecond part of every id: a fixed instant (2026-01-01T00:00:00Z), so ids still read as times.
const ID_EPOCH_NS: u64 = 1_767_225_600_000_000_000;

pub struct RrdFile {
    storage: MemorySinkStorage,
    encoder: Option<Encoder<BufWriter<AtomicFile>>>,
    tmp: PathBuf,
    dest: PathBuf,
    blueprint_id: StoreId,
    next_id: u64,
    uuids: HashMap<[u8; 16], [u8; 16]>,
}

/// Batches only on flush: chunk boundaries then depend on the logging calls, not on a clock.
fn batcher() -> ChunkBatcherConfig {
    ChunkBatcherConfig {
        flush_tick: std::time::Duration::MAX,
        flush_num_bytes: u64::MAX,
        flush_num_rows: u64::MAX,
        ..ChunkBatcherConfig::DEFAULT
    }
}

impl RrdFile {
    /// Starts a recording that will be written to `dest` by [`RrdFile::finish`].
    pub fn create(
        builder: RecordingStreamBuilder,
        app_id: &'static str,
        recording_id: &str,
        dest: &Path,
    ) -> Result<(RecordingStream, RrdFile)> {
        let (rec, storage) = builder
            .batcher_config(batcher())
            .memory()
            .context("starting the recording")?;
        // The wall-clock time of this run is not part of the data.
        rec.set_log_time_enabled(false);
        let file = AtomicFile::create(dest)?;
        let tmp = file.temp_path().to_path_buf();
        let encoder = Encoder::new_eager(
            CrateVersion::LOCAL,
            EncodingOptions::PROTOBUF_COMPRESSED,
            BufWriter::new(file),
        )
        .with_context(|| format!("writing {}", tmp.display()))?;
        let file = RrdFile {
            storage,
            encoder: Some(encoder),
            tmp,
            dest: dest.to_path_buf(),
            blueprint_id: StoreId::new(
                StoreKind::Blueprint,
                app_id,
                format!("{recording_id}-blueprint"),
            ),
            next_id: 0,
            uuids: HashMap::new(),
        };
        Ok((rec, file))
    }

    /// Writes out everything logged so far. Called once per episode to bound memory.
    pub fn drain(&mut self, rec: &RecordingStream) -> Result<()> {
        rec.flush_blocking()
            .map_err(|e| anyhow!("flushing the recording: {e}"))?;
        let msgs = self.storage.take();
        let out = self.renumber(msgs)?;
        let enc = self.encoder.as_mut().expect("encoder present until finish");
        for m in &out {
            enc.append(m)
                .with_context(|| format!("writing {}", self.tmp.display()))?;
        }
        Ok(())
    }

    /// Drains, closes the file and renames it into place. Returns the file size.
    pub fn finish(mut self, rec: &RecordingStream) -> Result<u64> {
        self.drain(rec)?;
        let mut enc = self.encoder.take().expect("encoder present until finish");
        enc.finish()
            .with_context(|| format!("writing {}", self.tmp.display()))?;
        let file = enc
            .into_inner()
            .with_context(|| format!("writing {}", self.tmp.display()))?
            .into_inner()
            .map_err(|e| e.into_error())
            .with_context(|| format!("writing {}", self.tmp.display()))?;
        file.commit()?;
        Ok(std::fs::metadata(&self.dest)
            .with_context(|| format!("reading {}", self.dest.display()))?
            .len())
    }

    fn renumber(&mut self, msgs: Vec<LogMsg>) -> Result<Vec<LogMsg>> {
        let mut infos = Vec::new();
        let mut chunks: Vec<(StoreId, Chunk)> = Vec::new();
        let mut commands = Vec::new();
        for m in msgs {
            match m {
                LogMsg::SetStoreInfo(mut s) => {
                    if s.info.store_id.kind() == StoreKind::Blueprint {
                        s.info.store_id = self.blueprint_id.clone();
                    }
                    infos.push(s);
                }
                LogMsg::ArrowMsg(store, msg) => {
                    let chunk = Chunk::from_arrow_msg(&msg)
                        .map_err(|e| anyhow!("decoding a chunk: {e}"))?;
                    chunks.push((store, chunk));
                }
                LogMsg::BlueprintActivationCommand(mut c) => {
                    c.blueprint_id = self.blueprint_id.clone();
                    commands.push(c);
                }
            }
        }

        // Rank every original row id: their clock order is the order of the logging calls.
        let mut all: Vec<RowId> = chunks
            .iter()
            .flat_map(|(_, c)| c.row_ids_slice().iter().copied())
            .collect();
        all.sort();
        all.dedup();
        let rank: HashMap<RowId, u64> = all
            .iter()
            .enumerate()
            .map(|(i, r)| (*r, i as u64))
            .collect();
        chunks.sort_by_key(|(_, c)| {
            (
                c.row_ids_slice().iter().map(|r| rank[r]).min(),
                c.entity_path().to_string(),
            )
        });

        let mut out = Vec::with_capacity(infos.len() + chunks.len() + commands.len());
        for mut s in infos {
            s.row_id = Tuid::from_nanos_and_inc(ID_EPOCH_NS, self.next_id);
            self.next_id += 1;
            out.push(LogMsg::SetStoreInfo(s));
        }
        let base = self.next_id;
        self.next_id += all.len() as u64;
        for (store, c) in chunks {
            let rows: Vec<RowId> = c
                .row_ids_slice()
                .iter()
                .map(|r| RowId::from_tuid(Tuid::from_nanos_and_inc(ID_EPOCH_NS, base + rank[r])))
                .collect();
            let id = ChunkId::from_tuid(Tuid::from_nanos_and_inc(ID_EPOCH_NS, self.next_id));
            self.next_id += 1;
            // The SDK's own blueprint stream stamps wall-clock `log_time`.
            let mut timelines = c.timelines().clone();
            if timelines.len() > 1 {
                timelines.retain(|name, _| name.as_str() != "log_time");
            }
            let c = Chunk::from_native_row_ids(
                id,
                c.entity_path().clone(),
                None,
                &rows,
                timelines,
                c.components().clone(),
            )
            .map_err(|e| anyhow!("renumbering chunk {}: {e}", c.entity_path()))?;
            let mut msg = c
                .to_arrow_msg()
                .map_err(|e| anyhow!("encoding chunk {}: {e}", c.entity_path()))?;
            if store.kind() == StoreKind::Blueprint {
                // After sorting, so the fixed ids follow the logging order.
                msg = ArrowMsg {
                    chunk_id: msg.chunk_id,
                    batch: self.replace_uuids(&msg.batch)?,
                    on_release: None,
                };
                out.push(LogMsg::ArrowMsg(self.blueprint_id.clone(), msg));
            } else {
                out.push(LogMsg::ArrowMsg(store, msg));
            }
        }
        out.extend(commands.into_iter().map(LogMsg::BlueprintActivationCommand));
        Ok(out)
    }

    /// Maps the blueprint's random view/container UUIDs, in order of first appearance, to fixed
    /// ones. They occur as text in entity paths and contents, and as 16 raw bytes (the root
    /// container), so the batch is rewritten at the byte level of its IPC form, where both keep
    /// their length.
    fn replace_uuids(&mut self, batch: &RecordBatch) -> Result<RecordBatch> {
        let mut bytes = Vec::new();
        {
            let mut w = StreamWriter::try_new(&mut bytes, batch.schema_ref())
                .map_err(|e| anyhow!("blueprint chunk to IPC: {e}"))?;
            w.write(batch)
                .map_err(|e| anyhow!("blueprint chunk to IPC: {e}"))?;
            w.finish()
                .map_err(|e| anyhow!("blueprint chunk to IPC: {e}"))?;
        }
        // Text forms sit right after `view/` or `container/`; raw forms are looked up at every
        // offset (one hash probe each), so the pass stays linear in the chunk size.
        for (at, found) in find_uuid_texts(&bytes) {
            let next = self.uuids.len() as u128;
            let new = *self.uuids.entry(found).or_insert_with(|| {
                (0x756e_696d_656d_4000_8000_0000_0000_0000u128 | next).to_be_bytes()
            });
            bytes[at..at + 36].copy_from_slice(uuid_text(&new).as_bytes());
        }
        let mut i = 0;
        while i + 16 <= bytes.len() {
            let key: [u8; 16] = bytes[i..i + 16].try_into().expect("16 bytes");
            match self.uuids.get(&key) {
                Some(new) => {
                    bytes[i..i + 16].copy_from_slice(new);
                    i += 16;
                }
                None => i += 1,
            }
        }
        let mut r = StreamReader::try_new(std::io::Cursor::new(bytes), None)
            .map_err(|e| anyhow!("blueprint chunk from IPC: {e}"))?;
        r.next()
            .ok_or_else(|| anyhow!("blueprint chunk from IPC: empty"))?
            .map_err(|e| anyhow!("blueprint chunk from IPC: {e}"))
    }
}

fn uuid_text(b: &[u8; 16]) -> String {
    let h: String = b.iter().map(|x| format!("{x:02x}")).collect();
    format!(
        "{}-{}-{}-{}-{}",
        &h[0..8],
        &h[8..12],
        &h[12..16],
        &h[16..20],
        &h[20..32]
    )
}

/// Every `view/<uuid>` or `container/<uuid>` in `bytes`: (offset of the UUID text, its bytes),
/// in order.
fn find_uuid_texts(bytes: &[u8]) -> Vec<(usize, [u8; 16])> {
    let mut out = Vec::new();
    for tag in [&b"view/"[..], &b"container/"[..]] {
        let mut i = 0;
        while let Some(p) = find(&bytes[i..], tag) {
            let s = i + p + tag.len();
            if let Some(u) = bytes.get(s..s + 36).and_then(parse_uuid) {
                out.push((s, u));
            }
            i = s;
        }
    }
    out.sort_by_key(|(s, _)| *s);
    out
}

fn parse_uuid(t: &[u8]) -> Option<[u8; 16]> {
    let hex: Vec<u8> = t.iter().copied().filter(|&c| c != b'-').collect();
    if hex.len() != 32 || [8, 13, 18, 23].iter().any(|&k| t[k] != b'-') {
        return None;
    }
    let mut out = [0u8; 16];
    for (k, o) in out.iter_mut().enumerate() {
        let s = std::str::from_utf8(&hex[2 * k..2 * k + 2]).ok()?;
        *o = u8::from_str_radix(s, 16).ok()?;
    }
    Some(out)
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uuid_text_round_trips() {
        let b: [u8; 16] = core::array::from_fn(|i| (i * 17) as u8);
        let t = uuid_text(&b);
        assert_eq!(t.len(), 36);
        assert_eq!(parse_uuid(t.as_bytes()), Some(b));
        let s = format!("xx/view/{t}/ViewContents container/{t}");
        let found = find_uuid_texts(s.as_bytes());
        assert_eq!(found.iter().map(|f| f.1).collect::<Vec<_>>(), vec![b, b]);
        assert_eq!(&s[found[0].0..found[0].0 + 36], t);
        assert_eq!(parse_uuid(b"not-a-uuid-at-all-not-a-uuid-at-all"), None);
    }
}
