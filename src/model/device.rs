//! Device selection by name: `cpu` (Burn's flex backend, always built) and `cuda[:N]` (only in
//! builds with the `cuda` feature, which enables burn's CubeCL CUDA backend).

use anyhow::{bail, Result};
use burn::tensor::Device;

/// `cpu`, `cuda` or `cuda:N`.
pub fn parse(spec: &str) -> Result<Device> {
    let s = spec.trim();
    match s {
        "cpu" | "flex" => Ok(Device::flex()),
        _ if s == "cuda" || s.starts_with("cuda:") => cuda(s),
        other => bail!("unknown device {other:?}: use cpu, cuda or cuda:N"),
    }
}

#[cfg(feature = "cuda")]
fn cuda(s: &str) -> Result<Device> {
    let idx: usize = match s.strip_prefix("cuda:") {
        Some(n) => n
            .parse()
            .map_err(|_| anyhow::anyhow!("device {s:?}: the CUDA index must be a number"))?,
        None => 0,
    };
    Ok(Device::cuda(idx))
}

#[cfg(not(feature = "cuda"))]
fn cuda(s: &str) -> Result<Device> {
    bail!("device {s:?}: this binary was built without CUDA; a `--features cuda` build is needed, and its first build downloads an LLVM bundle (docs/training.md, \"Scale\")")
}

/// Bytes the device's allocator holds now (`None` on CPU).
pub fn reserved_bytes(d: &Device) -> Option<u64> {
    d.memory_pool_usage().map(|u| u.bytes_reserved)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_errors_say_what_to_do() {
        assert!(parse("cpu").is_ok());
        assert!(parse("tpu").unwrap_err().to_string().contains("cpu, cuda"));
        #[cfg(not(feature = "cuda"))]
        assert!(parse("cuda:0")
            .unwrap_err()
            .to_string()
            .contains("features cuda"));
    }
}
