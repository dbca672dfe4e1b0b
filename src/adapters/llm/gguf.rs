//! A small GGUF reader and writer (format version 3): enough to check an adapter file before
//! llama.cpp sees it and to combine several LoRA adapters into one (see `lora`).
//!
//! Layout: magic `GGUF`, version, tensor count, key/value count, the key/values, the tensor infos
//! (name, dims, ggml type, offset into the data section), padding to `general.alignment`
//! (default 32), then the tensor data, each tensor aligned.

use std::path::Path;

/// ggml tensor types this module converts (others are carried as opaque bytes).
pub const TYPE_F32: u32 = 0;
pub const TYPE_F16: u32 = 1;
pub const TYPE_BF16: u32 = 30;

const DEFAULT_ALIGNMENT: u64 = 32;

#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    U8(u8),
    I8(i8),
    U16(u16),
    I16(i16),
    U32(u32),
    I32(i32),
    F32(f32),
    Bool(bool),
    Str(String),
    /// Element type code and elements.
    Array(u32, Vec<Value>),
    U64(u64),
    I64(i64),
    F64(f64),
}

impl Value {
    fn type_code(&self) -> u32 {
        match self {
            Value::U8(_) => 0,
            Value::I8(_) => 1,
            Value::U16(_) => 2,
            Value::I16(_) => 3,
            Value::U32(_) => 4,
            Value::I32(_) => 5,
            Value::F32(_) => 6,
            Value::Bool(_) => 7,
            Value::Str(_) => 8,
            Value::Array(..) => 9,
            Value::U64(_) => 10,
            Value::I64(_) => 11,
            Value::F64(_) => 12,
        }
    }

    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }

    pub fn as_f32(&self) -> Option<f32> {
        match self {
            Value::F32(v) => Some(*v),
            Value::F64(v) => Some(*v as f32),
            _ => None,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    pub name: String,
    /// ggml order: `dims[0]` is the contiguous (row) dimension.
    pub dims: Vec<u64>,
    pub ty: u32,
    pub data: Vec<u8>,
}

impl Tensor {
    pub fn elements(&self) -> u64 {
        self.dims.iter().product()
    }

    /// The values as f32, for F32, F16 and BF16 tensors.
    pub fn to_f32(&self) -> Option<Vec<f32>> {
        let n = self.elements() as usize;
        let v: Vec<f32> = match self.ty {
            TYPE_F32 => self
                .data
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            TYPE_F16 => self
                .data
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            TYPE_BF16 => self
                .data
                .chunks_exact(2)
                .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            _ => return None,
        };
        (v.len() >= n).then(|| v[..n].to_vec())
    }

    /// F16 values (rounded to nearest).
    pub fn from_f32_as_f16(name: &str, dims: Vec<u64>, values: &[f32]) -> Tensor {
        Tensor {
            name: name.to_string(),
            dims,
            ty: TYPE_F16,
            data: values
                .iter()
                .flat_map(|v| half::f16::from_f32(*v).to_le_bytes())
                .collect(),
        }
    }

    pub fn from_f32(name: &str, dims: Vec<u64>, values: &[f32]) -> Tensor {
        Tensor {
            name: name.to_string(),
            dims,
            ty: TYPE_F32,
            data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }
}

/// A whole GGUF file in memory.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Gguf {
    pub metadata: Vec<(String, Value)>,
    pub tensors: Vec<Tensor>,
}

#[derive(Debug, thiserror::Error)]
pub enum GgufError {
    /// The reason is in the message, not a source, so `{:#}` says it once.
    #[error("cannot read {path}: {io}")]
    Io { path: String, io: std::io::Error },
    #[error("{path} is not a GGUF file (it does not start with \"GGUF\")")]
    NotGguf { path: String },
    #[error("{path}: {message} (at byte {at}; truncated or damaged file?)")]
    Invalid {
        path: String,
        message: String,
        at: usize,
    },
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8], String> {
        let end = self
            .at
            .checked_add(n)
            .filter(|&e| e <= self.bytes.len())
            .ok_or_else(|| format!("needs {n} more bytes but the file ends"))?;
        let s = &self.bytes[self.at..end];
        self.at = end;
        Ok(s)
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], String> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }

    fn u32(&mut self) -> Result<u32, String> {
        Ok(u32::from_le_bytes(self.array()?))
    }

    fn u64(&mut self) -> Result<u64, String> {
        Ok(u64::from_le_bytes(self.array()?))
    }

    fn count(&mut self, what: &str) -> Result<usize, String> {
        let n = self.u64()?;
        // Every item takes at least one byte, so a count beyond the file is damage.
        if n > (self.bytes.len() - self.at) as u64 {
            return Err(format!("{what} count {n} is larger than the file"));
        }
        Ok(n as usize)
    }

    fn string(&mut self) -> Result<String, String> {
        let n = self.count("string length")?;
        String::from_utf8(self.take(n)?.to_vec()).map_err(|_| "a string is not UTF-8".to_string())
    }

    fn value(&mut self, ty: u32, depth: usize) -> Result<Value, String> {
        Ok(match ty {
            0 => Value::U8(self.array::<1>()?[0]),
            1 => Value::I8(i8::from_le_bytes(self.array()?)),
            2 => Value::U16(u16::from_le_bytes(self.array()?)),
            3 => Value::I16(i16::from_le_bytes(self.array()?)),
            4 => Value::U32(self.u32()?),
            5 => Value::I32(i32::from_le_bytes(self.array()?)),
            6 => Value::F32(f32::from_le_bytes(self.array()?)),
            7 => Value::Bool(self.array::<1>()?[0] != 0),
            8 => Value::Str(self.string()?),
            9 if depth == 0 => {
                let elem = self.u32()?;
                let n = self.count("array length")?;
                let mut items = Vec::with_capacity(n.min(1 << 20));
                for _ in 0..n {
                    items.push(self.value(elem, depth + 1)?);
                }
                Value::Array(elem, items)
            }
            10 => Value::U64(self.u64()?),
            11 => Value::I64(i64::from_le_bytes(self.array()?)),
            12 => Value::F64(f64::from_le_bytes(self.array()?)),
            _ => return Err(format!("unknown value type {ty}")),
        })
    }
}

fn align(n: u64, to: u64) -> u64 {
    n.div_ceil(to) * to
}

impl Gguf {
    pub fn read(path: &Path) -> Result<Gguf, GgufError> {
        let bytes = std::fs::read(path).map_err(|io| GgufError::Io {
            path: path.display().to_string(),
            io,
        })?;
        Self::parse(&bytes, &path.display().to_string())
    }

    pub fn parse(bytes: &[u8], path: &str) -> Result<Gguf, GgufError> {
        if bytes.len() < 4 || &bytes[..4] != b"GGUF" {
            return Err(GgufError::NotGguf { path: path.into() });
        }
        let mut r = Reader { bytes, at: 4 };
        Self::parse_body(&mut r).map_err(|message| GgufError::Invalid {
            path: path.into(),
            message,
            at: r.at,
        })
    }

    fn parse_body(r: &mut Reader<'_>) -> Result<Gguf, String> {
        let version = r.u32()?;
        if !(2..=3).contains(&version) {
            return Err(format!("GGUF version {version} is not supported (2 or 3)"));
        }
        let n_tensors = r.count("tensor")?;
        let n_kv = r.count("key/value")?;
        let mut metadata = Vec::with_capacity(n_kv);
        for _ in 0..n_kv {
            let key = r.string()?;
            let ty = r.u32()?;
            let value = r.value(ty, 0).map_err(|e| format!("{key}: {e}"))?;
            metadata.push((key, value));
        }
        let alignment = match metadata.iter().find(|(k, _)| k == "general.alignment") {
            Some((_, Value::U32(a))) if *a > 0 => u64::from(*a),
            _ => DEFAULT_ALIGNMENT,
        };
        let mut infos = Vec::with_capacity(n_tensors);
        for _ in 0..n_tensors {
            let name = r.string()?;
            let n_dims = r.u32()?;
            if n_dims > 4 {
                return Err(format!("tensor {name} has {n_dims} dimensions (at most 4)"));
            }
            let dims = (0..n_dims)
                .map(|_| r.u64())
                .collect::<Result<Vec<_>, _>>()?;
            let ty = r.u32()?;
            let offset = r.u64()?;
            infos.push((name, dims, ty, offset));
        }
        let data_start = align(r.at as u64, alignment);
        let len = r.bytes.len() as u64;
        // Sizes come from the offsets: each tensor runs to the next one (or the end of the file).
        let mut order: Vec<usize> = (0..infos.len()).collect();
        order.sort_by_key(|&i| infos[i].3);
        let mut ends = vec![len; infos.len()];
        for w in order.windows(2) {
            ends[w[0]] = data_start + infos[w[1]].3;
        }
        let mut tensors = Vec::with_capacity(infos.len());
        for (i, (name, dims, ty, offset)) in infos.into_iter().enumerate() {
            let start = data_start + offset;
            let mut end = ends[i];
            if let Some(size) = exact_size(ty, &dims) {
                end = end.min(start.saturating_add(size));
                if start + size > len {
                    return Err(format!("tensor {name} runs past the end of the file"));
                }
            }
            if start > end || end > len {
                return Err(format!("tensor {name} lies outside the file"));
            }
            tensors.push(Tensor {
                name,
                dims,
                ty,
                data: r.bytes[start as usize..end as usize].to_vec(),
            });
        }
        Ok(Gguf { metadata, tensors })
    }

    pub fn get(&self, key: &str) -> Option<&Value> {
        self.metadata.iter().find(|(k, _)| k == key).map(|(_, v)| v)
    }

    pub fn get_str(&self, key: &str) -> Option<&str> {
        self.get(key).and_then(Value::as_str)
    }

    /// Serialises in version 3 with the default alignment.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::new();
        out.extend_from_slice(b"GGUF");
        out.extend_from_slice(&3u32.to_le_bytes());
        out.extend_from_slice(&(self.tensors.len() as u64).to_le_bytes());
        let metadata: Vec<&(String, Value)> = self
            .metadata
            .iter()
            .filter(|(k, _)| k != "general.alignment")
            .collect();
        out.extend_from_slice(&(metadata.len() as u64).to_le_bytes());
        for (k, v) in metadata {
            put_string(&mut out, k);
            out.extend_from_slice(&v.type_code().to_le_bytes());
            put_value(&mut out, v);
        }
        let mut offset = 0u64;
        for t in &self.tensors {
            put_string(&mut out, &t.name);
            out.extend_from_slice(&(t.dims.len() as u32).to_le_bytes());
            for d in &t.dims {
                out.extend_from_slice(&d.to_le_bytes());
            }
            out.extend_from_slice(&t.ty.to_le_bytes());
            out.extend_from_slice(&offset.to_le_bytes());
            offset = align(offset + t.data.len() as u64, DEFAULT_ALIGNMENT);
        }
        for t in &self.tensors {
            out.resize(align(out.len() as u64, DEFAULT_ALIGNMENT) as usize, 0);
            out.extend_from_slice(&t.data);
        }
        out
    }
}

fn exact_size(ty: u32, dims: &[u64]) -> Option<u64> {
    let n: u64 = dims.iter().product();
    match ty {
        TYPE_F32 => Some(n * 4),
        TYPE_F16 | TYPE_BF16 => Some(n * 2),
        _ => None,
    }
}

fn put_string(out: &mut Vec<u8>, s: &str) {
    out.extend_from_slice(&(s.len() as u64).to_le_bytes());
    out.extend_from_slice(s.as_bytes());
}

fn put_value(out: &mut Vec<u8>, v: &Value) {
    match v {
        Value::U8(x) => out.push(*x),
        Value::I8(x) => out.extend_from_slice(&x.to_le_bytes()),
        Value::U16(x) => out.extend_from_slice(&x.to_le_bytes()),
        Value::I16(x) => out.extend_from_slice(&x.to_le_bytes()),
        Value::U32(x) => out.extend_from_slice(&x.to_le_bytes()),
        Value::I32(x) => out.extend_from_slice(&x.to_le_bytes()),
        Value::F32(x) => out.extend_from_slice(&x.to_le_bytes()),
        Value::Bool(x) => out.push(u8::from(*x)),
        Value::Str(s) => put_string(out, s),
        Value::Array(elem, items) => {
            out.extend_from_slice(&elem.to_le_bytes());
            out.extend_from_slice(&(items.len() as u64).to_le_bytes());
            for i in items {
                put_value(out, i);
            }
        }
        Value::U64(x) => out.extend_from_slice(&x.to_le_bytes()),
        Value::I64(x) => out.extend_from_slice(&x.to_le_bytes()),
        Value::F64(x) => out.extend_from_slice(&x.to_le_bytes()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Gguf {
        Gguf {
            metadata: vec![
                ("general.type".into(), Value::Str("adapter".into())),
                ("adapter.lora.alpha".into(), Value::F32(16.0)),
                (
                    "list".into(),
                    Value::Array(4, vec![Value::U32(1), Value::U32(7)]),
                ),
            ],
            tensors: vec![
                Tensor::from_f32("a", vec![3, 2], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]),
                Tensor {
                    name: "b".into(),
                    dims: vec![3],
                    ty: TYPE_F16,
                    data: [1.5f32, -2.0, 0.25]
                        .iter()
                        .flat_map(|v| half::f16::from_f32(*v).to_le_bytes())
                        .collect(),
                },
            ],
        }
    }

    #[test]
    fn round_trips() {
        let g = sample();
        let bytes = g.to_bytes();
        let back = Gguf::parse(&bytes, "x.gguf").unwrap();
        assert_eq!(back, g);
        assert_eq!(back.tensors[1].to_f32().unwrap(), vec![1.5, -2.0, 0.25]);
        assert_eq!(back.get_str("general.type"), Some("adapter"));
    }

    #[test]
    fn damaged_files_are_named() {
        let bytes = sample().to_bytes();
        for cut in [5, 20, 60, bytes.len() - 3] {
            let err = Gguf::parse(&bytes[..cut], "cut.gguf")
                .unwrap_err()
                .to_string();
            assert!(err.starts_with("cut.gguf: "), "{err}");
        }
        let err = Gguf::parse(b"PK\x03\x04", "a.zip").unwrap_err().to_string();
        assert_eq!(
            err,
            "a.zip is not a GGUF file (it does not start with \"GGUF\")"
        );
    }
}
