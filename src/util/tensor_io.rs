//! Named host tensors in safetensors files (model inputs, outputs and traces).

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{anyhow, bail, ensure, Context, Result};
use burn::tensor::{Tensor, TensorData};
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

/// A tensor's values on the host as f32; `name` is what an error calls the tensor.
///
/// A failed read or conversion is an error, never an empty Vec: the caller stores the values
/// under the tensor's shape, and an empty one would be written as a valid-looking tensor (or
/// sliced out of range later).
pub fn host_f32<const D: usize>(t: Tensor<D>, name: &str) -> Result<Vec<f32>> {
    let data = t
        .try_into_data()
        .map_err(|e| anyhow!("tensor {name}: reading it from the device failed: {e}"))?;
    data_f32(data, name)
}

/// [`host_f32`] for data already on the host.
pub fn data_f32(data: TensorData, name: &str) -> Result<Vec<f32>> {
    let (dtype, n) = (data.dtype(), data.num_elements());
    let v = data
        .try_into_vec_as::<f32>()
        .map_err(|e| anyhow!("tensor {name}: its {dtype:?} values cannot be read as f32: {e}"))?;
    ensure!(
        v.len() == n,
        "tensor {name}: read {} values, its shape holds {n}",
        v.len()
    );
    Ok(v)
}

/// A tensor as an f32 [`HostTensor`] of the same shape (see [`host_f32`]).
pub fn host_tensor<const D: usize>(t: Tensor<D>, name: &str) -> Result<HostTensor> {
    let shape = t.dims().to_vec();
    Ok(HostTensor::f32(shape, host_f32(t, name)?))
}

pub fn write_tensors(path: &Path, map: &TensorMap) -> Result<()> {
    // Streamed: each tensor's little-endian bytes are made when the writer reaches it, so a
    // file of N GB costs one tensor's copy, not two copies of the whole map (a full-size LoRA
    // checkpoint's optimizer state is 3.6 GB).
    for (k, t) in map {
        let n = match &t.data {
            HostData::F32(v) => v.len(),
            HostData::I64(v) => v.len(),
            HostData::U8(v) => v.len(),
        };
        ensure!(
            t.shape.iter().product::<usize>() == n,
            "tensor {k}: shape {:?} does not hold {n} values",
            t.shape
        );
    }
    safetensors::serialize_to_file(map.iter(), None, path)
        .with_context(|| format!("writing {}", path.display()))
}

impl safetensors::View for &HostTensor {
    fn dtype(&self) -> Dtype {
        match self.data {
            HostData::F32(_) => Dtype::F32,
            HostData::I64(_) => Dtype::I64,
            HostData::U8(_) => Dtype::U8,
        }
    }

    fn shape(&self) -> &[usize] {
        &self.shape
    }

    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        match &self.data {
            HostData::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            HostData::I64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            HostData::U8(v) => std::borrow::Cow::Borrowed(v.as_slice()),
        }
    }

    fn data_len(&self) -> usize {
        match &self.data {
            HostData::F32(v) => v.len() * 4,
            HostData::I64(v) => v.len() * 8,
            HostData::U8(v) => v.len(),
        }
    }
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

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::quantization::QuantScheme;
    use burn::tensor::{DType, Device};

    #[test]
    fn host_f32_reads_a_float_tensor() {
        let d = Device::flex();
        let t = Tensor::<2>::from_data(TensorData::new(vec![1.0f32, -2.0, 3.5, 0.0], [2, 2]), &d);
        let h = host_tensor(t, "x").unwrap();
        assert_eq!(h, HostTensor::f32(vec![2, 2], vec![1.0, -2.0, 3.5, 0.0]));
    }

    /// Quantized values have no f32 cast. The old `.convert::<f32>().try_into_vec::<f32>()
    /// .unwrap_or_default()` panicked in `convert` on them, and any `try_into_vec` failure became
    /// an empty Vec stored under the full shape.
    #[test]
    fn unreadable_dtype_is_an_error_naming_the_tensor() {
        let q =
            TensorData::from_bytes_vec(vec![0u8; 8], [4], DType::QFloat(QuantScheme::default()));
        let e = format!(
            "{:#}",
            data_f32(q, "expert.layers.0.q_proj.lora_a").unwrap_err()
        );
        assert!(e.contains("tensor expert.layers.0.q_proj.lora_a"), "{e}");
        assert!(e.contains("QFloat"), "{e}");
    }
}
