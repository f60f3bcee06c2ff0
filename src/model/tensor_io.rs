//! Named host tensors in safetensors files (model inputs, outputs and traces).

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use safetensors::{Dtype, SafeTensors};

#[derive(Clone, Debug, PartialEq)]
pub enum HostData {
    F32(Vec<f32>),
    I64(Vec<i64>),
    U8(Vec<u8>),
}

#[derive(Clone, Debug, PartialEq)]
pub struct HostTensor {
    pub shape: Vec<usize>,
    pub data: HostData,
}

impl HostTensor {
    pub fn f32(shape: Vec<usize>, v: Vec<f32>) -> Self {
        Self {
            shape,
            data: HostData::F32(v),
        }
    }
    pub fn i64(shape: Vec<usize>, v: Vec<i64>) -> Self {
        Self {
            shape,
            data: HostData::I64(v),
        }
    }
    pub fn u8(shape: Vec<usize>, v: Vec<u8>) -> Self {
        Self {
            shape,
            data: HostData::U8(v),
        }
    }

    /// Values as f32 (integers converted).
    pub fn to_f32(&self) -> Vec<f32> {
        match &self.data {
            HostData::F32(v) => v.clone(),
            HostData::I64(v) => v.iter().map(|&x| x as f32).collect(),
            HostData::U8(v) => v.iter().map(|&x| x as f32).collect(),
        }
    }

    pub fn to_i64(&self) -> Vec<i64> {
        match &self.data {
            HostData::F32(v) => v.iter().map(|&x| x as i64).collect(),
            HostData::I64(v) => v.clone(),
            HostData::U8(v) => v.iter().map(|&x| x as i64).collect(),
        }
    }
}

pub type TensorMap = BTreeMap<String, HostTensor>;

pub fn write_tensors(path: &Path, map: &TensorMap) -> Result<()> {
    let mut bufs = Vec::with_capacity(map.len());
    for (k, t) in map {
        let (dtype, bytes): (Dtype, Vec<u8>) = match &t.data {
            HostData::F32(v) => (Dtype::F32, v.iter().flat_map(|x| x.to_le_bytes()).collect()),
            HostData::I64(v) => (Dtype::I64, v.iter().flat_map(|x| x.to_le_bytes()).collect()),
            HostData::U8(v) => (Dtype::U8, v.clone()),
        };
        bufs.push((k.clone(), dtype, t.shape.clone(), bytes));
    }
    let mut views = Vec::with_capacity(bufs.len());
    for (k, dtype, shape, bytes) in &bufs {
        views.push((
            k.clone(),
            safetensors::tensor::TensorView::new(*dtype, shape.clone(), bytes)
                .with_context(|| format!("tensor {k}"))?,
        ));
    }
    let out = safetensors::serialize(views, None).context("serialising tensors")?;
    std::fs::write(path, out).with_context(|| format!("writing {}", path.display()))
}

pub fn read_tensors(path: &Path) -> Result<TensorMap> {
    Ok(read_tensors_with_metadata(path)?.0)
}

/// The tensors and the file's `__metadata__` string map (empty when absent).
pub fn read_tensors_with_metadata(path: &Path) -> Result<(TensorMap, BTreeMap<String, String>)> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let (_, header) = SafeTensors::read_metadata(&bytes)
        .with_context(|| format!("parsing {}", path.display()))?;
    let meta: BTreeMap<String, String> = header
        .metadata()
        .clone()
        .map(|m| m.into_iter().collect())
        .unwrap_or_default();
    let st =
        SafeTensors::deserialize(&bytes).with_context(|| format!("parsing {}", path.display()))?;
    let mut map = TensorMap::new();
    for (k, v) in st.tensors() {
        let b = v.data();
        let data = match v.dtype() {
            Dtype::F32 => HostData::F32(
                b.chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect(),
            ),
            Dtype::F64 => HostData::F32(
                b.chunks_exact(8)
                    .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32)
                    .collect(),
            ),
            Dtype::BF16 => HostData::F32(
                b.chunks_exact(2)
                    .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
                    .collect(),
            ),
            Dtype::F16 => HostData::F32(
                b.chunks_exact(2)
                    .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                    .collect(),
            ),
            Dtype::I64 => HostData::I64(
                b.chunks_exact(8)
                    .map(|c| i64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
                    .collect(),
            ),
            Dtype::I32 => HostData::I64(
                b.chunks_exact(4)
                    .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as i64)
                    .collect(),
            ),
            Dtype::U8 | Dtype::BOOL => HostData::U8(b.to_vec()),
            other => bail!(
                "{}: tensor {k} has unsupported dtype {other:?}",
                path.display()
            ),
        };
        map.insert(
            k,
            HostTensor {
                shape: v.shape().to_vec(),
                data,
            },
        );
    }
    Ok((map, meta))
}

/// Looks a tensor up by name, with the file in the error.
pub fn get<'a>(map: &'a TensorMap, name: &str, file: &str) -> Result<&'a HostTensor> {
    map.get(name).with_context(|| {
        format!(
            "{file}: no tensor named `{name}` (have: {})",
            map.keys().cloned().collect::<Vec<_>>().join(", ")
        )
    })
}
