//! LoRA adapters given as `--lora PATH[:SCALE]`, several allowed.
//!
//! One adapter goes to llama.cpp as it is. llama.cpp applies a set of adapters per context, but
//! the binding sets one at a time (each call replaces the set), so several adapters are combined
//! here into one exact equivalent first: a LoRA update is `s·B·A` with `s = scale·alpha/rank`, and
//! `Σ sᵢ·Bᵢ·Aᵢ = [s₁B₁ … sₙBₙ]·[A₁; …; Aₙ]` — one adapter of rank `Σ rankᵢ` with the scales folded
//! into B (and alpha 0, so llama.cpp applies it at scale 1). Combining needs F32/F16/BF16 tensors,
//! which is what llama.cpp's converter writes by default.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::LlmError;
use super::gguf::{Gguf, Tensor, Value};

/// One `--lora` argument.
#[derive(Debug, Clone, PartialEq)]
pub struct LoraSpec {
    pub path: PathBuf,
    pub scale: f32,
}

impl LoraSpec {
    /// `PATH` or `PATH:SCALE` (scale 1 when absent). A path that itself contains `:` works when the
    /// part after the last `:` is not a number.
    pub fn parse(arg: &str) -> Result<LoraSpec, String> {
        if let Some((path, scale)) = arg.rsplit_once(':')
            && let Ok(s) = scale.parse::<f32>()
        {
            if !s.is_finite() {
                return Err(format!("LoRA scale \"{scale}\" is not a finite number"));
            }
            if path.is_empty() {
                return Err("--lora needs a file before the scale (PATH:SCALE)".into());
            }
            return Ok(LoraSpec {
                path: PathBuf::from(path),
                scale: s,
            });
        }
        if arg.is_empty() {
            return Err("--lora needs a file (PATH or PATH:SCALE)".into());
        }
        Ok(LoraSpec {
            path: PathBuf::from(arg),
            scale: 1.0,
        })
    }
}

impl std::fmt::Display for LoraSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let name = self
            .path
            .file_name()
            .map(|n| n.to_string_lossy())
            .unwrap_or_else(|| self.path.to_string_lossy());
        write!(f, "{name}×{}", self.scale)
    }
}

/// What llama.cpp loads: one adapter file and its scale.
#[derive(Debug)]
pub struct PreparedLora {
    pub path: PathBuf,
    pub scale: f32,
    /// A combined adapter written for this run: a file created exclusively under a random
    /// name (never one planted in its place), deleted when this is dropped.
    _temporary: Option<tempfile::TempPath>,
}

fn bad(path: &Path, message: &str) -> LlmError {
    LlmError::ModelFile(format!("LoRA adapter {}: {message}", path.display()))
}

/// Reads an adapter file, unchecked.
fn read_gguf(path: &Path) -> Result<Gguf, LlmError> {
    Gguf::read(path).map_err(|e| LlmError::ModelFile(format!("LoRA adapter: {e}")))
}

/// Reads an adapter and checks it is a LoRA for a model of architecture `arch`.
fn read_adapter(path: &Path, arch: &str) -> Result<Gguf, LlmError> {
    let g = read_gguf(path)?;
    check_adapter(&g, path, arch)?;
    Ok(g)
}

/// Checks that `g`, read from `path`, is a LoRA for a model of architecture `arch`.
fn check_adapter(g: &Gguf, path: &Path, arch: &str) -> Result<(), LlmError> {
    match g.get_str("general.type") {
        Some("adapter") => {}
        Some(other) => {
            return Err(bad(
                path,
                &format!(
                    "general.type is \"{other}\", not \"adapter\" (is it a model file? pass models with --model)"
                ),
            ));
        }
        None => return Err(bad(path, "has no general.type; not a llama.cpp adapter")),
    }
    match g.get_str("adapter.type") {
        Some("lora") => {}
        other => {
            return Err(bad(
                path,
                &format!(
                    "adapter.type is {other:?}, not \"lora\" (control vectors are not LoRA adapters)"
                ),
            ));
        }
    }
    match g.get_str("general.architecture") {
        Some(a) if a == arch => {}
        other => {
            return Err(bad(
                path,
                &format!(
                    "is for architecture {}, but the model is {arch}",
                    other.unwrap_or("(none)")
                ),
            ));
        }
    }
    // llama.cpp reads these with typed getters that abort the process on another type.
    let alpha_ok = match g.get("adapter.lora.alpha") {
        None => true,
        Some(Value::F32(a)) => a.is_finite(),
        Some(_) => false,
    };
    let alignment_ok = match g.get("general.alignment") {
        None => true,
        Some(Value::U32(a)) => a.is_power_of_two(),
        Some(_) => false,
    };
    for (key, ok, wanted) in [
        ("adapter.lora.alpha", alpha_ok, "a finite f32"),
        ("general.alignment", alignment_ok, "a power-of-two u32"),
    ] {
        if !ok {
            return Err(bad(
                path,
                &format!("{key} must be {wanted} (it is {:?})", g.get(key)),
            ));
        }
    }
    Ok(())
}

/// Checks the adapters against the model's architecture and gives llama.cpp one file.
pub fn prepare(specs: &[LoraSpec], arch: &str) -> Result<Option<PreparedLora>, LlmError> {
    match specs {
        [] => Ok(None),
        [one] => {
            read_adapter(&one.path, arch)?;
            Ok(Some(PreparedLora {
                path: one.path.clone(),
                scale: one.scale,
                _temporary: None,
            }))
        }
        many => {
            let adapters = many
                .iter()
                .map(|s| read_adapter(&s.path, arch).map(|g| (s, g)))
                .collect::<Result<Vec<_>, _>>()?;
            let merged = combine(&adapters, arch)?;
            let cannot = |e: std::io::Error| {
                LlmError::ModelFile(format!("cannot write the combined LoRA adapter: {e}"))
            };
            let mut file = tempfile::Builder::new()
                .prefix("inteliplan-lora-")
                .suffix(".gguf")
                .tempfile()
                .map_err(cannot)?;
            std::io::Write::write_all(&mut file, &merged.to_bytes()).map_err(cannot)?;
            let temporary = file.into_temp_path();
            Ok(Some(PreparedLora {
                path: temporary.to_path_buf(),
                scale: 1.0,
                _temporary: Some(temporary),
            }))
        }
    }
}

/// One adapter of rank `Σ rankᵢ` equal to the scaled sum of the given ones.
pub fn combine(adapters: &[(&LoraSpec, Gguf)], arch: &str) -> Result<Gguf, LlmError> {
    // base tensor name → per adapter: (A, B, factor)
    let mut pairs: BTreeMap<String, Vec<(&Tensor, &Tensor, f32, &Path)>> = BTreeMap::new();
    for (spec, g) in adapters {
        let path = spec.path.as_path();
        if g.get("adapter.alora.invocation_tokens").is_some() {
            return Err(bad(
                path,
                "is an activated LoRA (aLoRA); it can only be used on its own",
            ));
        }
        let alpha = g
            .get("adapter.lora.alpha")
            .and_then(Value::as_f32)
            .unwrap_or(0.0);
        for a in &g.tensors {
            let Some(base) = a.name.strip_suffix(".lora_a") else {
                continue;
            };
            let b_name = format!("{base}.lora_b");
            let b = g
                .tensors
                .iter()
                .find(|t| t.name == b_name)
                .ok_or_else(|| bad(path, &format!("{} has no matching {b_name}", a.name)))?;
            if a.dims.len() != 2 || b.dims.len() != 2 {
                return Err(bad(path, &format!("{base}: LoRA tensors must be matrices")));
            }
            let rank = b.dims[0] as f32;
            let factor = if alpha != 0.0 {
                spec.scale * alpha / rank
            } else {
                spec.scale
            };
            pairs
                .entry(base.to_string())
                .or_default()
                .push((a, b, factor, path));
        }
    }
    let mut tensors = Vec::new();
    for (base, parts) in &pairs {
        // token_embd is stored flipped: A is [rank, vocab], B is [rank, embd] (see llama.cpp's
        // adapter loader); every other weight has A [in, rank], B [rank, out].
        let flipped = base == "token_embd.weight";
        let values = |t: &Tensor, path: &Path| {
            t.to_f32().ok_or_else(|| {
                bad(
                    path,
                    &format!(
                        "{} has ggml type {}; combining adapters needs F32, F16 or BF16 tensors (convert with --outtype f16)",
                        t.name, t.ty
                    ),
                )
            })
        };
        let (a0, b0, _, p0) = parts[0];
        let mut a_parts = Vec::new();
        let mut b_parts = Vec::new();
        for &(a, b, factor, path) in parts {
            let same = if flipped {
                a.dims[1] == a0.dims[1] && b.dims[1] == b0.dims[1] && a.dims[0] == b.dims[0]
            } else {
                a.dims[0] == a0.dims[0] && b.dims[1] == b0.dims[1] && a.dims[1] == b.dims[0]
            };
            if !same {
                return Err(bad(
                    path,
                    &format!(
                        "{base}: shapes A {:?} B {:?} do not match {} (A {:?} B {:?})",
                        a.dims,
                        b.dims,
                        p0.display(),
                        a0.dims,
                        b0.dims
                    ),
                ));
            }
            let rank = b.dims[0] as usize;
            let av = values(a, path)?;
            let mut bv = values(b, path)?;
            bv.iter_mut().for_each(|v| *v *= factor);
            a_parts.push((av, rank));
            b_parts.push((bv, rank));
        }
        let total: usize = b_parts.iter().map(|p| p.1).sum();
        let (a, a_dims) = if flipped {
            (join_rows(&a_parts), vec![total as u64, a0.dims[1]])
        } else {
            (
                a_parts.iter().flat_map(|p| p.0.iter().copied()).collect(),
                vec![a0.dims[0], total as u64],
            )
        };
        let b = join_rows(&b_parts);
        tensors.push(Tensor::from_f32(&format!("{base}.lora_a"), a_dims, &a));
        tensors.push(Tensor::from_f32(
            &format!("{base}.lora_b"),
            vec![total as u64, b0.dims[1]],
            &b,
        ));
    }
    let names: Vec<String> = adapters.iter().map(|(s, _)| s.to_string()).collect();
    Ok(Gguf {
        metadata: vec![
            ("general.architecture".into(), Value::Str(arch.into())),
            ("general.type".into(), Value::Str("adapter".into())),
            (
                "general.name".into(),
                Value::Str(format!("combined {}", names.join(" + "))),
            ),
            ("adapter.type".into(), Value::Str("lora".into())),
        ],
        tensors,
    })
}

/// The adapters in `specs` combined into one file's worth (`combine`), for shipping: every
/// adapter must be a LoRA for the same architecture, the tensors are stored in F16 (as our
/// trainer writes them), and `adapter.lora.alpha` is the combined rank, so llama.cpp applies it
/// at factor 1 and `finetune --init` can start from it at `--rank R --alpha R`. With `rank`,
/// each weight's combined update is cut to that rank (`truncate`); the second value is then the
/// largest share of an update's norm that was cut (0 without).
pub fn combine_files(specs: &[LoraSpec], rank: Option<usize>) -> Result<(Gguf, f64), LlmError> {
    if specs.len() < 2 {
        return Err(LlmError::ModelFile(
            "combining needs at least two adapters (--lora A[:SCALE] --lora B[:SCALE])".into(),
        ));
    }
    let first = read_gguf(&specs[0].path)?;
    let arch = first
        .get_str("general.architecture")
        .ok_or_else(|| bad(&specs[0].path, "has no general.architecture"))?
        .to_string();
    let mut adapters = vec![(&specs[0], first)];
    for s in &specs[1..] {
        adapters.push((s, read_gguf(&s.path)?));
    }
    for (s, g) in &adapters {
        check_adapter(g, &s.path, &arch)?;
    }
    let mut merged = combine(&adapters, &arch)?;
    let cut = match rank {
        Some(k) => truncate(&mut merged, k)?,
        None => 0.0,
    };
    // Our own keys (the prompt set an adapter was trained with) carry over when every part
    // agrees: a combined adapter is served the way its parts were.
    let ours: std::collections::BTreeSet<&str> = adapters
        .iter()
        .flat_map(|(_, g)| g.metadata.iter().map(|(k, _)| k.as_str()))
        .filter(|k| k.starts_with("inteliplan."))
        .collect();
    for key in ours {
        let (spec0, g0) = &adapters[0];
        let value = g0.get(key);
        if let Some((spec, g)) = adapters.iter().find(|(_, g)| g.get(key) != value) {
            return Err(bad(
                &spec.path,
                &format!(
                    "has {key} = {:?}, but {} has {value:?}: adapters trained with different prompt sets cannot be combined",
                    g.get(key),
                    spec0.path.display()
                ),
            ));
        }
        if let Some(v) = value {
            merged.metadata.push((key.to_string(), v.clone()));
        }
    }
    let rank = merged
        .tensors
        .iter()
        .find(|t| t.name.ends_with(".lora_b") && !t.name.starts_with("token_embd"))
        .map(|t| t.dims[0])
        .ok_or_else(|| bad(&specs[0].path, "holds no LoRA tensors"))?;
    for t in &mut merged.tensors {
        let v = t.to_f32().expect("combine writes F32 tensors");
        *t = Tensor::from_f32_as_f16(&t.name, t.dims.clone(), &v);
    }
    merged
        .metadata
        .push(("adapter.lora.alpha".into(), Value::F32(rank as f32)));
    Ok((merged, cut))
}

/// Cuts every weight's update in `merged` (an adapter with its factors folded into B, as
/// `combine` writes it) to rank `k`: the update's best rank-`k` approximation in Frobenius norm
/// (Eckart–Young), from the SVD of the small core of `B·A`'s two QR factors, never the dense
/// matrix. The kept singular values are split evenly between the two factors. An update of
/// rank below `k` is padded with zeros, so that every pair has rank `k`. Returns the largest
/// share of an update's norm that was cut, over all weights.
pub fn truncate(merged: &mut Gguf, k: usize) -> Result<f64, LlmError> {
    use nalgebra::DMatrix;
    if k == 0 {
        return Err(LlmError::ModelFile("a LoRA rank must be at least 1".into()));
    }
    let bases: Vec<String> = merged
        .tensors
        .iter()
        .filter_map(|t| t.name.strip_suffix(".lora_a").map(str::to_string))
        .collect();
    let mut worst = 0.0f64;
    for base in bases {
        let find = |name: &str| merged.tensors.iter().position(|t| t.name == name);
        let (Some(ia), Some(ib)) = (
            find(&format!("{base}.lora_a")),
            find(&format!("{base}.lora_b")),
        ) else {
            return Err(LlmError::ModelFile(format!(
                "{base}: a LoRA pair lacks its lora_b"
            )));
        };
        let (a, b) = (&merged.tensors[ia], &merged.tensors[ib]);
        let values = |t: &Tensor| {
            t.to_f32().ok_or_else(|| {
                LlmError::ModelFile(format!("{}: ggml type {} cannot be cut", t.name, t.ty))
            })
        };
        let (av, bv) = (values(a)?, values(b)?);
        let r = b.dims[0] as usize;
        // The update is `L·Rᵀ` with L [m×r] and R [n×r]: for token_embd (stored flipped) L is A
        // [vocab×r] and R is B [embd×r]; otherwise L is B [out×r] and Rᵀ is A [r×in].
        let flipped = base == "token_embd.weight";
        let (m, n) = (a.dims[1] as usize, b.dims[1] as usize);
        let (l, rt) = if flipped {
            (
                DMatrix::from_row_slice(m, r, &to_f64(&av)),
                DMatrix::from_row_slice(n, r, &to_f64(&bv)),
            )
        } else {
            let n_in = a.dims[0] as usize;
            (
                DMatrix::from_row_slice(n, r, &to_f64(&bv)),
                DMatrix::from_row_slice(r, n_in, &to_f64(&av)).transpose(),
            )
        };
        let (m_rows, n_rows) = (l.nrows(), rt.nrows());
        let (ql, rl) = l.qr().unpack();
        let (qr, rr) = rt.qr().unpack();
        let svd = (rl * rr.transpose()).svd(true, true);
        let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
            return Err(LlmError::ModelFile(format!(
                "{base}: the SVD did not converge"
            )));
        };
        let sv = svd.singular_values;
        let mut order: Vec<usize> = (0..sv.len()).collect();
        order.sort_by(|&i, &j| sv[j].total_cmp(&sv[i]));
        let total: f64 = sv.iter().map(|s| s * s).sum();
        let cut: f64 = order.iter().skip(k).map(|&i| sv[i] * sv[i]).sum();
        if total > 0.0 {
            worst = worst.max((cut / total).sqrt());
        }
        let mut lk = DMatrix::<f64>::zeros(m_rows, k);
        let mut rk = DMatrix::<f64>::zeros(n_rows, k);
        for (c, &i) in order.iter().take(k).enumerate() {
            let w = sv[i].sqrt();
            lk.set_column(c, &(&ql * u.column(i) * w));
            rk.set_column(c, &(&qr * v_t.row(i).transpose() * w));
        }
        // Row-major data of a column-major matrix is that of its transpose.
        let rows = |x: &DMatrix<f64>| -> Vec<f32> {
            x.transpose().as_slice().iter().map(|&v| v as f32).collect()
        };
        let (a_new, b_new) = if flipped {
            (
                Tensor::from_f32(&a.name, vec![k as u64, m as u64], &rows(&lk)),
                Tensor::from_f32(&b.name, vec![k as u64, n as u64], &rows(&rk)),
            )
        } else {
            (
                Tensor::from_f32(&a.name, vec![a.dims[0], k as u64], &rows(&rk.transpose())),
                Tensor::from_f32(&b.name, vec![k as u64, n as u64], &rows(&lk)),
            )
        };
        merged.tensors[ia] = a_new;
        merged.tensors[ib] = b_new;
    }
    Ok(worst)
}

fn to_f64(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| f64::from(x)).collect()
}

/// Matrices with rows of width `rankᵢ` (and the same number of rows), joined side by side.
fn join_rows(parts: &[(Vec<f32>, usize)]) -> Vec<f32> {
    let rows = parts.first().map_or(0, |(v, r)| v.len() / (*r).max(1));
    let mut out = Vec::with_capacity(parts.iter().map(|p| p.0.len()).sum());
    for j in 0..rows {
        for (v, r) in parts {
            out.extend_from_slice(&v[j * r..(j + 1) * r]);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn adapter(alpha: f32, tensors: Vec<Tensor>) -> Gguf {
        Gguf {
            metadata: vec![
                ("general.architecture".into(), Value::Str("gemma3".into())),
                ("general.type".into(), Value::Str("adapter".into())),
                ("adapter.type".into(), Value::Str("lora".into())),
                ("adapter.lora.alpha".into(), Value::F32(alpha)),
            ],
            tensors,
        }
    }

    /// Dense `B·A` of a normal (non-embedding) LoRA pair: [out][in].
    fn product(a: &Tensor, b: &Tensor) -> Vec<Vec<f32>> {
        dense(a, b, false)
    }

    /// Dense update of a LoRA pair: [out][in], or for a flipped (token_embd) pair, whose A is
    /// [vocab×r] and B [embd×r], [vocab][embd].
    fn dense(a: &Tensor, b: &Tensor, flipped: bool) -> Vec<Vec<f32>> {
        let r = b.dims[0] as usize;
        let (rows, cols) = if flipped {
            (a.dims[1] as usize, b.dims[1] as usize)
        } else {
            (b.dims[1] as usize, a.dims[0] as usize)
        };
        let (av, bv) = (a.to_f32().unwrap(), b.to_f32().unwrap());
        let left = |x: usize, k: usize| {
            if flipped {
                av[x * r + k]
            } else {
                bv[x * r + k]
            }
        };
        let right = |y: usize, k: usize| {
            if flipped {
                bv[y * r + k]
            } else {
                av[k * cols + y]
            }
        };
        (0..rows)
            .map(|x| {
                (0..cols)
                    .map(|y| (0..r).map(|k| left(x, k) * right(y, k)).sum())
                    .collect()
            })
            .collect()
    }

    #[test]
    fn parses_lora_arguments() {
        let p = |s: &str| LoraSpec::parse(s);
        assert_eq!(p("a.gguf").unwrap().scale, 1.0);
        assert_eq!(p("a.gguf:0.5").unwrap().scale, 0.5);
        assert_eq!(p("c:/x/a.gguf").unwrap().path, PathBuf::from("c:/x/a.gguf"));
        assert!(p(":2").is_err());
        assert!(p("a.gguf:inf").is_err());
        assert!(p("").is_err());
    }

    #[test]
    fn combined_adapter_equals_the_scaled_sum() {
        // Weight 3 in → 2 out. Adapter 1: rank 1, alpha 2 (factor scale·2/1); adapter 2: rank 2,
        // alpha 0 (factor = scale).
        let a1 = Tensor::from_f32("blk.0.attn_q.weight.lora_a", vec![3, 1], &[1.0, 2.0, 3.0]);
        let b1 = Tensor::from_f32("blk.0.attn_q.weight.lora_b", vec![1, 2], &[0.5, -1.0]);
        let a2 = Tensor::from_f32(
            "blk.0.attn_q.weight.lora_a",
            vec![3, 2],
            &[0.0, 1.0, 0.0, 1.0, 0.0, 1.0],
        );
        let b2 = Tensor::from_f32(
            "blk.0.attn_q.weight.lora_b",
            vec![2, 2],
            &[1.0, 2.0, 3.0, 4.0],
        );
        let s1 = LoraSpec::parse("one.gguf:0.5").unwrap();
        let s2 = LoraSpec::parse("two.gguf:3").unwrap();
        let g1 = adapter(2.0, vec![a1.clone(), b1.clone()]);
        let g2 = adapter(0.0, vec![a2.clone(), b2.clone()]);
        let merged = combine(&[(&s1, g1), (&s2, g2)], "gemma3").unwrap();
        assert_eq!(merged.get("adapter.lora.alpha"), None);
        let ma = &merged.tensors[0];
        let mb = &merged.tensors[1];
        assert_eq!((ma.dims.clone(), mb.dims.clone()), (vec![3, 3], vec![3, 2]));
        let got = product(ma, mb);
        let (p1, p2) = (product(&a1, &b1), product(&a2, &b2));
        for o in 0..2 {
            for i in 0..3 {
                let want = 0.5 * 2.0 * p1[o][i] + 3.0 * p2[o][i];
                assert!(
                    (got[o][i] - want).abs() < 1e-6,
                    "{o},{i}: {} vs {want}",
                    got[o][i]
                );
            }
        }
        // Through the file format and back, unchanged.
        assert_eq!(Gguf::parse(&merged.to_bytes(), "m").unwrap(), merged);
    }

    #[test]
    fn combined_files_average_two_runs_in_f16_at_factor_one() {
        let dir = tempfile::tempdir().unwrap();
        let write = |name: &str, a: &[f32], b: &[f32]| {
            let mut g = adapter(
                2.0,
                vec![
                    Tensor::from_f32_as_f16("blk.0.attn_q.weight.lora_a", vec![3, 1], a),
                    Tensor::from_f32_as_f16("blk.0.attn_q.weight.lora_b", vec![1, 2], b),
                ],
            );
            let set = if name == "other.gguf" {
                "other.toml"
            } else {
                "finetuned.toml"
            };
            g.metadata
                .push(("inteliplan.prompt_set".into(), Value::Str(set.into())));
            let path = dir.path().join(name);
            std::fs::write(&path, g.to_bytes()).unwrap();
            (path, g)
        };
        let (p1, g1) = write("one.gguf", &[1.0, 2.0, 3.0], &[0.5, -1.0]);
        let (p2, g2) = write("two.gguf", &[0.25, 0.0, -1.0], &[2.0, 1.0]);
        let spec = |p: &Path| LoraSpec::parse(&format!("{}:0.5", p.display())).unwrap();
        let (merged, cut) = combine_files(&[spec(&p1), spec(&p2)], None).unwrap();
        assert_eq!(cut, 0.0);
        assert_eq!(merged.get("adapter.lora.alpha"), Some(&Value::F32(2.0)));
        assert_eq!(
            merged.get_str("inteliplan.prompt_set"),
            Some("finetuned.toml")
        );
        assert!(
            merged
                .tensors
                .iter()
                .all(|t| t.ty == super::super::gguf::TYPE_F16)
        );
        let got = product(&merged.tensors[0], &merged.tensors[1]);
        let (w1, w2) = (
            product(&g1.tensors[0], &g1.tensors[1]),
            product(&g2.tensors[0], &g2.tensors[1]),
        );
        for o in 0..2 {
            for i in 0..3 {
                // Each part at alpha 2, rank 1 and scale 0.5: factor 1; the merged file's alpha
                // equals its rank, so its own factor is 1 too.
                let want = w1[o][i] + w2[o][i];
                assert!(
                    (got[o][i] - want).abs() < 2e-3,
                    "{o},{i}: {} vs {want}",
                    got[o][i]
                );
            }
        }
        let (p3, _) = write("other.gguf", &[1.0, 1.0, 1.0], &[1.0, 1.0]);
        let sets = combine_files(&[spec(&p1), spec(&p3)], None)
            .unwrap_err()
            .to_string();
        assert!(sets.contains("different prompt sets"), "{sets}");
        let one = combine_files(&[spec(&p1)], None).unwrap_err().to_string();
        assert!(one.contains("at least two"), "{one}");
        let missing = combine_files(&[spec(&p1), spec(&dir.path().join("none.gguf"))], None)
            .unwrap_err()
            .to_string();
        assert!(missing.contains("none.gguf"), "{missing}");
    }

    /// Cut to rank k, the combined update is the best rank-k approximation of the exact sum:
    /// its error is the norm of the singular values cut, as a dense SVD of the sum says, and the
    /// reported share is that error; at the sum's own rank or above nothing is lost.
    #[test]
    fn truncated_combination_is_the_best_approximation_of_that_rank() {
        use rand::{Rng, SeedableRng};
        let dir = tempfile::tempdir().unwrap();
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(3);
        let mut part = |name: &str| {
            let mut v =
                |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect() };
            // Rank 2: attn_q with 5 inputs and 4 outputs, token_embd with 6 tokens and 3 dims.
            let g = adapter(
                2.0,
                vec![
                    Tensor::from_f32_as_f16("blk.0.attn_q.weight.lora_a", vec![5, 2], &v(10)),
                    Tensor::from_f32_as_f16("blk.0.attn_q.weight.lora_b", vec![2, 4], &v(8)),
                    Tensor::from_f32_as_f16("token_embd.weight.lora_a", vec![2, 6], &v(12)),
                    Tensor::from_f32_as_f16("token_embd.weight.lora_b", vec![2, 3], &v(6)),
                ],
            );
            let path = dir.path().join(name);
            std::fs::write(&path, g.to_bytes()).unwrap();
            (path, g)
        };
        let (p1, g1) = part("one.gguf");
        let (p2, g2) = part("two.gguf");
        let spec = |p: &Path| LoraSpec::parse(&format!("{}:0.5", p.display())).unwrap();
        let specs = [spec(&p1), spec(&p2)];
        // Each part enters at factor 0.5·alpha/rank = 0.5.
        let exact = |flipped: bool, i: usize| {
            let (w1, w2) = (
                dense(&g1.tensors[i], &g1.tensors[i + 1], flipped),
                dense(&g2.tensors[i], &g2.tensors[i + 1], flipped),
            );
            let (rows, cols) = (w1.len(), w1[0].len());
            nalgebra::DMatrix::from_fn(rows, cols, |o, c| {
                0.5 * f64::from(w1[o][c]) + 0.5 * f64::from(w2[o][c])
            })
        };
        let want = [exact(false, 0), exact(true, 2)];
        for k in [1usize, 2, 4, 6] {
            let (merged, cut) = combine_files(&specs, Some(k)).unwrap();
            assert_eq!(
                merged.get("adapter.lora.alpha"),
                Some(&Value::F32(k as f32))
            );
            let mut worst = 0.0f64;
            for (i, w) in want.iter().enumerate() {
                let (a, b) = (&merged.tensors[2 * i], &merged.tensors[2 * i + 1]);
                assert_eq!(b.dims[0], k as u64, "{}", b.name);
                let got = dense(a, b, i == 1);
                let err = nalgebra::DMatrix::from_fn(w.nrows(), w.ncols(), |o, c| {
                    f64::from(got[o][c]) - w[(o, c)]
                })
                .norm();
                let mut sv: Vec<f64> = w
                    .clone()
                    .svd(false, false)
                    .singular_values
                    .iter()
                    .copied()
                    .collect();
                sv.sort_by(|x, y| y.total_cmp(x));
                let best: f64 = sv.iter().skip(k).map(|s| s * s).sum::<f64>().sqrt();
                // F16 storage costs about 1e-3 of each value.
                assert!(
                    (err - best).abs() < 5e-3 * w.norm(),
                    "rank {k}, {}: {err} vs {best}",
                    b.name
                );
                worst = worst.max(best / w.norm());
            }
            assert!(
                (cut - worst).abs() < 1e-5,
                "rank {k}: reported {cut}, {worst}"
            );
            if k >= 3 {
                assert!(
                    cut < 1e-6,
                    "rank {k} keeps the sum of two rank-2 updates: {cut}"
                );
            } else {
                assert!(cut > 1e-3, "rank {k} must cut something: {cut}");
            }
        }
        let zero = combine_files(&specs, Some(0)).unwrap_err().to_string();
        assert!(zero.contains("at least 1"), "{zero}");
    }

    #[test]
    fn mismatched_adapters_are_refused() {
        let a = Tensor::from_f32("w.lora_a", vec![3, 1], &[1.0; 3]);
        let b = Tensor::from_f32("w.lora_b", vec![1, 2], &[1.0; 2]);
        let a_other = Tensor::from_f32("w.lora_a", vec![4, 1], &[1.0; 4]);
        let s1 = LoraSpec::parse("one.gguf").unwrap();
        let s2 = LoraSpec::parse("two.gguf").unwrap();
        let err = combine(
            &[
                (&s1, adapter(0.0, vec![a, b.clone()])),
                (&s2, adapter(0.0, vec![a_other, b])),
            ],
            "gemma3",
        )
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("two.gguf") && err.contains("do not match"),
            "{err}"
        );
    }
}
