//! Device selection by name: `cpu` (Burn's flex backend, always built), `cuda[:N]` (only in
//! builds with the `cuda` feature, which enables burn's CubeCL CUDA backend) and `tch` /
//! `tch-cuda[:N]` (only with the `tch` feature: LibTorch from an installed PyTorch, docs/gpu.md).

use anyhow::{bail, Result};
use burn::tensor::Device;

/// `cpu`, `cuda`, `cuda:N`, `tch`, `tch-cuda` or `tch-cuda:N`.
pub fn parse(spec: &str) -> Result<Device> {
    let s = spec.trim();
    match s {
        "cpu" | "flex" => Ok(Device::flex()),
        _ if s == "cuda" || s.starts_with("cuda:") => cuda(s),
        _ if s == "tch" || s.starts_with("tch-cuda") => tch(s),
        other => bail!("unknown device {other:?}: use cpu, cuda, cuda:N, tch or tch-cuda:N"),
    }
}

#[cfg(any(feature = "cuda", feature = "tch"))]
fn index(s: &str, prefix: &str) -> Result<usize> {
    match s.strip_prefix(prefix).and_then(|r| r.strip_prefix(':')) {
        Some(n) => n
            .parse()
            .map_err(|_| anyhow::anyhow!("device {s:?}: the CUDA index must be a number")),
        None if s == prefix => Ok(0),
        None => bail!("device {s:?}: write {prefix} or {prefix}:N"),
    }
}

#[cfg(feature = "tch")]
#[allow(deprecated)] // burn 0.22 deprecates burn-tch in favour of CubeCL; it is the PyTorch path
fn tch(s: &str) -> Result<Device> {
    if s == "tch" {
        return Ok(Device::libtorch());
    }
    Ok(Device::libtorch_cuda(index(s, "tch-cuda")?))
}

#[cfg(not(feature = "tch"))]
fn tch(s: &str) -> Result<Device> {
    bail!("device {s:?}: this binary was built without LibTorch; build with `--features tch` against an installed PyTorch 2.9.0 (docs/gpu.md, \"LibTorch\")")
}

#[cfg(feature = "cuda")]
fn cuda(s: &str) -> Result<Device> {
    Ok(Device::cuda(index(s, "cuda")?))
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
        assert!(parse("cuda:x").is_err());
        assert!(parse("tch-cudax").is_err());
        #[cfg(not(feature = "tch"))]
        assert!(parse("tch")
            .unwrap_err()
            .to_string()
            .contains("features tch"));
        #[cfg(feature = "tch")]
        assert!(parse("tch").is_ok());
        #[cfg(not(feature = "cuda"))]
        assert!(parse("cuda:0")
            .unwrap_err()
            .to_string()
            .contains("features cuda"));
    }
}
