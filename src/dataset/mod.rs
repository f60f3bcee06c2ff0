//! LeRobot datasets on disk, v2.1 and v3.0: metadata, streaming per-episode reads, same-version
//! writes of new datasets and of added columns, statistics and video frames.

pub mod bench;
pub mod create;
pub mod image;
pub mod import;
pub mod meta;
pub mod mp4;
pub mod parquet_io;
pub mod reader;
pub mod stats;
pub mod video;
pub mod writer;

pub use create::{CreateOptions, CreateSummary, DatasetWriter, Frames, VideoCodec};
pub use meta::{EpisodeMeta, Feature, Info, Meta, Version, VideoSegment};
pub use reader::{Dataset, Episode};
pub use writer::{write_dataset, ColumnData, NewColumn, WriteOptions, WriteSummary};
