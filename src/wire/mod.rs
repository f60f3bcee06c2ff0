//! openpi's policy wire format: WebSocket (RFC 6455 via tungstenite, no extensions) carrying
//! msgpack maps, numpy arrays as tagged maps (`{b"__ndarray__": True, b"data", b"dtype", b"shape"}`).

pub mod msgpack;
pub mod websocket;

use std::time::Duration;

pub use msgpack::{decode, encode, NdArray, Value};
pub use websocket::{accept, connect, refuse, Accepted, Keepalive, Message, Request, WebSocket};

/// Bounds applied to everything read from a peer.
#[derive(Debug, Clone)]
pub struct Limits {
    /// Largest WebSocket message (all fragments together) and largest msgpack input, in bytes.
    pub max_message: usize,
    /// Deepest nesting of msgpack arrays/maps.
    pub max_depth: usize,
    /// Most msgpack elements in one decoded value (array items + map pairs, all levels).
    pub max_items: usize,
    /// Largest HTTP request/response head in the handshake.
    pub max_header: usize,
    /// Read timeout during the server handshake (restored to none afterwards).
    pub handshake_timeout: Option<Duration>,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_message: 64 << 20,
            max_depth: 64,
            max_items: 1 << 20,
            max_header: 16 << 10,
            handshake_timeout: Some(Duration::from_secs(10)),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum WireError {
    #[error("i/o: {0}")]
    Io(#[from] std::io::Error),
    #[error("msgpack truncated: needed {needed} more byte(s) at offset {offset}")]
    Truncated { offset: usize, needed: usize },
    #[error("msgpack invalid at offset {offset}: {msg}")]
    Invalid { offset: usize, msg: String },
    #[error("msgpack nesting deeper than the limit {limit}")]
    TooDeep { limit: usize },
    #[error("{what} of {size} exceeds the limit {limit}")]
    TooLarge {
        what: &'static str,
        size: u64,
        limit: u64,
    },
    #[error("msgpack: {count} trailing byte(s) after the value")]
    TrailingBytes { count: usize },
    #[error("cannot encode: {0}")]
    Encode(String),
    #[error("ndarray: {0}")]
    NdArray(String),
    #[error("websocket handshake: {0}")]
    Handshake(String),
    #[error("websocket protocol error: {0}")]
    Protocol(String),
    #[error("websocket message of {size} bytes exceeds the limit {limit} (closed with 1009)")]
    MessageTooBig { size: u64, limit: u64 },
    #[error("websocket text message is not valid UTF-8 (closed with 1007)")]
    InvalidUtf8,
    #[error("websocket connection closed{}", match .0 { Some((c, r)) => format!(" by peer with {c} {r:?}"), None => String::new() })]
    Closed(Option<(u16, String)>),
}

impl WireError {
    /// True for a read or write that hit the socket's timeout (the connection stays usable).
    pub fn is_timeout(&self) -> bool {
        matches!(self, WireError::Io(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut))
    }
}
