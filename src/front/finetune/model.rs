//! Gemma 3 for training: the base weights dequantised from the project's GGUF file (frozen), LoRA
//! pairs on chosen projections (trained), a forward pass that computes logits only at the positions
//! a loss needs, and backward passes that never form a gradient for a frozen weight.
//!
//! The architecture is llama.cpp's `gemma3` graph, since llama.cpp serves the adapter: embeddings
//! scaled by √n_embd; per block an RMS-normed attention (q/k RMS norms per head, NeoX RoPE with base
//! 10 000 on sliding-window layers and `rope.freq_base` on every sixth, global layer, queries
//! scaled by 1/√head_dim, one key/value head shared by the query heads), post-attention norm and
//! residual, then a GELU-gated MLP with pre and post norms and residual; a final norm and the tied
//! embedding as output matrix.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use candle_core::quantized::gguf_file;
use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Device, Layout, Shape, Tensor, Var};
use rand::{Rng, SeedableRng};
use rayon::prelude::*;

/// A candle error as text (candle's errors carry backtraces we do not show).
pub fn err(e: candle_core::Error) -> anyhow::Error {
    anyhow::anyhow!("{e}")
}

type R<T> = anyhow::Result<T>;

/// The projections a LoRA pair can sit on, by their names in the GGUF file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Target {
    Q,
    K,
    V,
    O,
    Gate,
    Up,
    Down,
}

impl Target {
    pub const ALL: [Target; 7] = [
        Target::Q,
        Target::K,
        Target::V,
        Target::O,
        Target::Gate,
        Target::Up,
        Target::Down,
    ];

    /// The short name `--targets` takes.
    pub fn short(self) -> &'static str {
        match self {
            Target::Q => "q",
            Target::K => "k",
            Target::V => "v",
            Target::O => "o",
            Target::Gate => "gate",
            Target::Up => "up",
            Target::Down => "down",
        }
    }

    /// The weight's name in a block of the GGUF file.
    pub fn gguf(self) -> &'static str {
        match self {
            Target::Q => "attn_q",
            Target::K => "attn_k",
            Target::V => "attn_v",
            Target::O => "attn_output",
            Target::Gate => "ffn_gate",
            Target::Up => "ffn_up",
            Target::Down => "ffn_down",
        }
    }

    /// The weight's full name in block `layer`, as LoRA tensors extend it.
    pub fn weight_in(self, layer: usize) -> String {
        format!("blk.{layer}.{}.weight", self.gguf())
    }

    /// `q,k,v,o,gate,up,down` (any subset, any order; `all` for every one).
    pub fn parse_list(text: &str) -> Result<Vec<Target>, String> {
        if text.trim() == "all" {
            return Ok(Target::ALL.to_vec());
        }
        let mut out = Vec::new();
        for part in text.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let t = Target::ALL
                .into_iter()
                .find(|t| t.short() == part)
                .ok_or_else(|| {
                    format!("unknown target \"{part}\"; choose among q,k,v,o,gate,up,down or all")
                })?;
            if !out.contains(&t) {
                out.push(t);
            }
        }
        if out.is_empty() {
            return Err("--targets names no projection".into());
        }
        out.sort();
        Ok(out)
    }
}

/// Hyper-parameters read from the GGUF metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    pub n_layer: usize,
    pub n_embd: usize,
    pub n_head: usize,
    pub n_kv: usize,
    pub head_dim: usize,
    pub eps: f32,
    pub rope_base: f32,
    pub rope_base_swa: f32,
    pub window: usize,
    pub n_vocab: usize,
}

impl Config {
    /// llama.cpp's gemma3: every sixth layer attends globally, the others in a sliding window.
    pub fn is_swa(&self, layer: usize) -> bool {
        layer % 6 < 5
    }
}

struct Block {
    attn_norm: RmsNorm,
    q_norm: RmsNorm,
    k_norm: RmsNorm,
    post_attn_norm: RmsNorm,
    ffn_norm: RmsNorm,
    post_ffw_norm: RmsNorm,
    /// [out, in], by target.
    w: BTreeMap<Target, Tensor>,
}

/// The frozen base model.
pub struct Base {
    pub cfg: Config,
    /// [n_vocab, n_embd]: input embedding and (tied) output matrix.
    embd: Tensor,
    blocks: Vec<Block>,
    out_norm: RmsNorm,
    /// cos / sin tables per RoPE base (global, sliding), [position][head_dim/2].
    rope: [Arc<(Vec<f32>, Vec<f32>)>; 2],
}

/// Longest sequence the RoPE tables cover.
const MAX_POS: usize = 4096;

impl Base {
    /// Reads and dequantises every weight of a gemma3 GGUF file into f32.
    pub fn load(path: &Path) -> R<Base> {
        let mut file = std::fs::File::open(path)
            .map_err(|e| anyhow::anyhow!("cannot open {}: {e}", path.display()))?;
        let ct = gguf_file::Content::read(&mut file)
            .map_err(|e| anyhow::anyhow!("{} is not a GGUF file: {e}", path.display()))?;
        let arch = ct
            .metadata
            .get("general.architecture")
            .and_then(|v| v.to_string().ok().cloned())
            .unwrap_or_default();
        if arch != "gemma3" {
            anyhow::bail!(
                "fine-tuning supports gemma3 models; {} is \"{arch}\"",
                path.display()
            );
        }
        let md = |k: &str| {
            ct.metadata
                .get(&format!("gemma3.{k}"))
                .ok_or_else(|| anyhow::anyhow!("{} has no gemma3.{k}", path.display()))
        };
        let u = |k: &str| -> R<usize> { Ok(md(k)?.to_u32().map_err(err)? as usize) };
        let f = |k: &str| -> R<f32> { md(k)?.to_f32().map_err(err) };
        let dev = Device::Cpu;
        let mut get = |name: &str| -> R<Tensor> {
            ct.tensor(&mut file, name, &dev)
                .and_then(|q| q.dequantize(&dev))
                .map_err(|e| anyhow::anyhow!("{}: tensor {name}: {e}", path.display()))
        };
        let embd = get("token_embd.weight")?;
        let (n_vocab, n_embd) = embd.dims2().map_err(err)?;
        let cfg = Config {
            n_layer: u("block_count")?,
            n_embd,
            n_head: u("attention.head_count")?,
            n_kv: u("attention.head_count_kv")?,
            head_dim: u("attention.key_length")?,
            eps: f("attention.layer_norm_rms_epsilon")?,
            rope_base: f("rope.freq_base").unwrap_or(1_000_000.0),
            rope_base_swa: 10_000.0,
            window: u("attention.sliding_window").unwrap_or(512),
            n_vocab,
        };
        if cfg.n_kv != 1 || !cfg.head_dim.is_multiple_of(2) {
            anyhow::bail!(
                "{}: fine-tuning supports models with one key/value head (Gemma 3 270M and 1B); this one has {}",
                path.display(),
                cfg.n_kv
            );
        }
        // The norm weights as the kernels take them, once.
        let norm = |w: Tensor| norm_op(&w, cfg.eps);
        let mut blocks = Vec::with_capacity(cfg.n_layer);
        for i in 0..cfg.n_layer {
            let mut w = BTreeMap::new();
            for t in Target::ALL {
                w.insert(t, get(&t.weight_in(i))?);
            }
            blocks.push(Block {
                attn_norm: norm(get(&format!("blk.{i}.attn_norm.weight"))?)?,
                q_norm: norm(get(&format!("blk.{i}.attn_q_norm.weight"))?)?,
                k_norm: norm(get(&format!("blk.{i}.attn_k_norm.weight"))?)?,
                post_attn_norm: norm(get(&format!("blk.{i}.post_attention_norm.weight"))?)?,
                ffn_norm: norm(get(&format!("blk.{i}.ffn_norm.weight"))?)?,
                post_ffw_norm: norm(get(&format!("blk.{i}.post_ffw_norm.weight"))?)?,
                w,
            });
        }
        let out_norm = norm(get("output_norm.weight")?)?;
        let table = |base: f32| {
            let half = cfg.head_dim / 2;
            let mut cos = Vec::with_capacity(MAX_POS * half);
            let mut sin = Vec::with_capacity(MAX_POS * half);
            for p in 0..MAX_POS {
                for i in 0..half {
                    let theta =
                        (p as f64) * (base as f64).powf(-2.0 * i as f64 / cfg.head_dim as f64);
                    cos.push(theta.cos() as f32);
                    sin.push(theta.sin() as f32);
                }
            }
            Arc::new((cos, sin))
        };
        let rope = [table(cfg.rope_base), table(cfg.rope_base_swa)];
        Ok(Base {
            cfg,
            embd,
            blocks,
            out_norm,
            rope,
        })
    }

    /// (in, out) of a target's weight.
    pub fn shape_of(&self, t: Target) -> R<(usize, usize)> {
        let (out, inp) = self.blocks[0].w[&t].dims2().map_err(err)?;
        Ok((inp, out))
    }

    /// Logits at `at` (indices into `tokens`) for the next token: [at.len(), n_vocab], or only the
    /// vocabulary rows in `vocab` when given ([at.len(), vocab.len()]).
    pub fn forward(
        &self,
        lora: Option<&Lora>,
        tokens: &[u32],
        at: &[usize],
        vocab: Option<&Tensor>,
    ) -> R<Tensor> {
        let mut pack = Pack::default();
        pack.push(tokens, at);
        self.forward_pack(lora, &pack, vocab)
    }

    /// `forward` of several sequences at once, packed one after another: each attends only to
    /// itself and has its own positions, so the result equals separate runs (the matrix products
    /// are larger, which is what makes it faster).
    pub fn forward_pack(
        &self,
        lora: Option<&Lora>,
        pack: &Pack,
        vocab: Option<&Tensor>,
    ) -> R<Tensor> {
        let cfg = &self.cfg;
        let (tokens, at) = (&pack.tokens, &pack.at);
        let n = tokens.len();
        if n == 0 || pack.pos.iter().any(|&p| p >= MAX_POS) || at.iter().any(|&i| i >= n) {
            anyhow::bail!(
                "cannot run {n} tokens (positions below {MAX_POS}) with outputs at {at:?}"
            );
        }
        let starts = Arc::new(pack.start.clone());
        let pos = Arc::new(pack.pos.clone());
        let dev = Device::Cpu;
        let ids = Tensor::new(tokens.as_slice(), &dev).map_err(err)?;
        let mut x = self
            .embd
            .index_select(&ids, 0)
            .and_then(|e| e.affine((cfg.n_embd as f64).sqrt(), 0.0))
            .map_err(err)?;
        let (hd, nh, nkv) = (cfg.head_dim, cfg.n_head, cfg.n_kv);
        for (li, b) in self.blocks.iter().enumerate() {
            let lin = |x: &Tensor, t: Target| -> R<Tensor> {
                linear(x, &b.w[&t], lora.and_then(|l| l.pair(li, t)))
            };
            let swa = cfg.is_swa(li);
            let rope = &self.rope[usize::from(swa)];
            let h = rms_norm(&x, &b.attn_norm)?;
            let q = lin(&h, Target::Q)?;
            let k = lin(&h, Target::K)?;
            let v = lin(&h, Target::V)?;
            let q = rms_norm(&q.reshape((n * nh, hd)).map_err(err)?, &b.q_norm)?;
            let k = rms_norm(&k.reshape((n * nkv, hd)).map_err(err)?, &b.k_norm)?;
            let q = apply_rope(&q, rope, &pos, nh, hd)?
                .affine(1.0 / (hd as f64).sqrt(), 0.0)
                .map_err(err)?;
            let k = apply_rope(&k, rope, &pos, nkv, hd)?;
            // One key/value head: the queries as rows (token-major, [n·heads, hd]) against the
            // keys [n, hd] need no transposes, and the output [n·heads, hd] is already [n, heads·hd].
            let scores = q.matmul(&k.t().map_err(err)?).map_err(err)?;
            let window = if swa { cfg.window } else { usize::MAX };
            let p = scores
                .apply_op1(CausalSoftmax {
                    starts: starts.clone(),
                    heads: nh,
                    window,
                })
                .map_err(err)?;
            let o = p
                .matmul(&v)
                .and_then(|o| o.reshape((n, nh * hd)))
                .map_err(err)?;
            let o = lin(&o, Target::O)?;
            let o = rms_norm(&o, &b.post_attn_norm)?;
            x = (x + o).map_err(err)?;
            let h = rms_norm(&x, &b.ffn_norm)?;
            let g = lin(&h, Target::Gate)?.contiguous().map_err(err)?;
            let u = lin(&h, Target::Up)?.contiguous().map_err(err)?;
            let m = lin(&g.apply_op2(&u, GeluGate).map_err(err)?, Target::Down)?;
            let m = rms_norm(&m, &b.post_ffw_norm)?;
            x = (x + m).map_err(err)?;
        }
        let idx: Vec<u32> = at.iter().map(|&i| i as u32).collect();
        let idx = Tensor::new(idx.as_slice(), &dev).map_err(err)?;
        let h = x.index_select(&idx, 0).map_err(err)?;
        let h = rms_norm(&h, &self.out_norm)?;
        frozen_matmul(&h, vocab.unwrap_or(&self.embd))
    }

    /// The embedding rows of `ids` ([ids.len(), n_embd]): the output matrix of a loss restricted
    /// to those tokens.
    pub fn vocab_rows(&self, ids: &[u32]) -> R<Tensor> {
        let idx = Tensor::new(ids, &Device::Cpu).map_err(err)?;
        self.embd.index_select(&idx, 0).map_err(err)
    }
}

/// Sequences packed into one run: tokens one after another, each token's position within its
/// sequence and the index of its sequence's first token, and the indices whose logits are wanted.
#[derive(Debug, Clone, Default)]
pub struct Pack {
    pub tokens: Vec<u32>,
    pub pos: Vec<usize>,
    pub start: Vec<usize>,
    pub at: Vec<usize>,
}

impl Pack {
    /// Appends a sequence; `at` indexes into it.
    pub fn push(&mut self, tokens: &[u32], at: &[usize]) {
        let start = self.tokens.len();
        self.tokens.extend_from_slice(tokens);
        self.pos.extend(0..tokens.len());
        self.start.extend(std::iter::repeat_n(start, tokens.len()));
        self.at.extend(at.iter().map(|&i| start + i));
    }

    pub fn len(&self) -> usize {
        self.tokens.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tokens.is_empty()
    }
}

/// The trained LoRA pairs: for each (layer, target), A [rank, in] and B [out, rank]; the update is
/// `alpha/rank · B·A`, as llama.cpp applies an adapter with `adapter.lora.alpha`.
pub struct Lora {
    pub rank: usize,
    pub alpha: f32,
    pub pairs: BTreeMap<(usize, Target), (Var, Var)>,
}

impl Lora {
    /// A from a seeded uniform(±1/√in) (PEFT's default), B zero: the adapter starts as a no-op.
    pub fn new(base: &Base, targets: &[Target], rank: usize, alpha: f32, seed: u64) -> R<Lora> {
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed ^ 0x10_7a);
        let mut pairs = BTreeMap::new();
        for layer in 0..base.cfg.n_layer {
            for &t in targets {
                let (inp, out) = base.shape_of(t)?;
                let bound = 1.0 / (inp as f32).sqrt();
                let a: Vec<f32> = (0..rank * inp)
                    .map(|_| rng.random_range(-bound..bound))
                    .collect();
                let a = Tensor::from_vec(a, (rank, inp), &Device::Cpu).map_err(err)?;
                let b = Tensor::zeros((out, rank), DType::F32, &Device::Cpu).map_err(err)?;
                pairs.insert(
                    (layer, t),
                    (
                        Var::from_tensor(&a).map_err(err)?,
                        Var::from_tensor(&b).map_err(err)?,
                    ),
                );
            }
        }
        Ok(Lora { rank, alpha, pairs })
    }

    pub fn scale(&self) -> f64 {
        self.alpha as f64 / self.rank as f64
    }

    fn pair(&self, layer: usize, t: Target) -> Option<(&Tensor, &Tensor, f64)> {
        self.pairs
            .get(&(layer, t))
            .map(|(a, b)| (a.as_tensor(), b.as_tensor(), self.scale()))
    }

    /// Every trained tensor, in a fixed order (A then B of each pair).
    pub fn vars(&self) -> Vec<&Var> {
        self.pairs.values().flat_map(|(a, b)| [a, b]).collect()
    }

    pub fn parameters(&self) -> usize {
        self.vars().iter().map(|v| v.elem_count()).sum()
    }
}

/// `x·Wᵀ (+ s·x·Aᵀ·Bᵀ)`.
fn linear(x: &Tensor, w: &Tensor, lora: Option<(&Tensor, &Tensor, f64)>) -> R<Tensor> {
    let y = frozen_matmul(x, w)?;
    match lora {
        None => Ok(y),
        Some((a, b, s)) => {
            // Scaled at rank width, before B widens it.
            let d = x
                .matmul(&a.t().map_err(err)?)
                .and_then(|t| t.affine(s, 0.0))
                .and_then(|t| t.matmul(&b.t()?))
                .map_err(err)?;
            (y + d).map_err(err)
        }
    }
}

/// `x·Wᵀ` for a frozen `W` [out, in]: the product is taken outside the graph and attached to `x`
/// by an op whose backward is `grad·W` alone (candle's matmul would also form the gradient of
/// `W`, as large as `W`, and throw it away).
fn frozen_matmul(x: &Tensor, w: &Tensor) -> R<Tensor> {
    let y = x
        .detach()
        .matmul(&w.t().map_err(err)?)
        .and_then(|y| y.contiguous())
        .map_err(err)?;
    x.apply_op2(&y, Frozen { w: w.clone() }).map_err(err)
}

fn slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        candle_core::bail!("{what}: f32 only")
    };
    let Some((a, b)) = l.contiguous_offsets() else {
        candle_core::bail!("{what}: contiguous input only")
    };
    Ok(&v[a..b])
}

struct Frozen {
    w: Tensor,
}

impl CustomOp2 for Frozen {
    fn name(&self) -> &'static str {
        "frozen-matmul"
    }
    fn cpu_fwd(
        &self,
        _: &CpuStorage,
        _: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let y = slice(s2, l2, "frozen-matmul")?;
        Ok((CpuStorage::F32(y.to_vec()), l2.shape().clone()))
    }
    fn bwd(
        &self,
        _: &Tensor,
        _: &Tensor,
        _: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        Ok((Some(grad.matmul(&self.w)?), None))
    }
}

/// A backward pass as a second op on (an input or the result, the incoming gradient).
fn backward<O: CustomOp2>(
    of: &Tensor,
    grad: &Tensor,
    op: O,
) -> candle_core::Result<Option<Tensor>> {
    Ok(Some(of.apply_op2_no_bwd(&grad.contiguous()?, &op)?))
}

/// Two contiguous f32 inputs of a binary op.
fn slices<'a>(
    (s1, l1): (&'a CpuStorage, &Layout),
    (s2, l2): (&'a CpuStorage, &Layout),
    what: &str,
) -> candle_core::Result<(&'a [f32], &'a [f32])> {
    Ok((slice(s1, l1, what)?, slice(s2, l2, what)?))
}

/// RMS norm over the last dimension with a frozen weight: `x / rms(x) · w`.
/// The kernel of an RMS norm with weight `w`.
fn norm_op(w: &Tensor, eps: f32) -> R<RmsNorm> {
    let w = w
        .flatten_all()
        .and_then(|w| w.to_vec1::<f32>())
        .map_err(err)?;
    Ok(RmsNorm {
        w: Arc::new(w),
        eps,
    })
}

fn rms_norm(x: &Tensor, op: &RmsNorm) -> R<Tensor> {
    x.contiguous()
        .and_then(|x| x.apply_op1(op.clone()))
        .map_err(err)
}

#[derive(Clone)]
struct RmsNorm {
    w: Arc<Vec<f32>>,
    eps: f32,
}

impl RmsNorm {
    fn inv_rms(&self, row: &[f32]) -> f32 {
        let ms = row.iter().map(|v| v * v).sum::<f32>() / row.len() as f32;
        1.0 / (ms + self.eps).sqrt()
    }
}

impl CustomOp1 for RmsNorm {
    fn name(&self) -> &'static str {
        "rms-norm"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = slice(s, l, "rms-norm")?;
        let d = self.w.len();
        let mut out = vec![0f32; x.len()];
        x.par_chunks_exact(d)
            .zip(out.par_chunks_exact_mut(d))
            .for_each(|(row, o)| {
                let r = self.inv_rms(row);
                for ((o, &v), &w) in o.iter_mut().zip(row).zip(self.w.iter()) {
                    *o = v * r * w;
                }
            });
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
    fn bwd(&self, arg: &Tensor, _: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        backward(arg, grad, RmsNormBwd(self.clone()))
    }
}

/// dx = r·(g·w − n·mean(g·w·n)) with n = x·r.
struct RmsNormBwd(RmsNorm);

impl CustomOp2 for RmsNormBwd {
    fn name(&self) -> &'static str {
        "rms-norm-bwd"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (x, g) = slices((s1, l1), (s2, l2), "rms-norm-bwd")?;
        let w = &self.0.w;
        let d = w.len();
        let mut out = vec![0f32; x.len()];
        x.par_chunks_exact(d)
            .zip(g.par_chunks_exact(d))
            .zip(out.par_chunks_exact_mut(d))
            .for_each(|((row, gr), o)| {
                let r = self.0.inv_rms(row);
                let dot: f32 = row
                    .iter()
                    .zip(gr)
                    .zip(w.iter())
                    .map(|((&v, &g), &w)| g * w * v * r)
                    .sum::<f32>()
                    / d as f32;
                for (((o, &v), &g), &w) in o.iter_mut().zip(row).zip(gr).zip(w.iter()) {
                    *o = r * (g * w - v * r * dot);
                }
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// `gelu(g)·u` with GELU's tanh form (ggml's): one pass forward, one backward.
struct GeluGate;

const GELU_C: f32 = 0.797_884_6; // √(2/π)
const GELU_A: f32 = 0.044_715;

fn gelu_parts(g: f32) -> (f32, f32) {
    // gelu(g) = ½g(1 + tanh(c(g + a g³))) and its derivative.
    let inner = GELU_C * (g + GELU_A * g * g * g);
    let t = inner.tanh();
    let value = 0.5 * g * (1.0 + t);
    let slope = 0.5 * (1.0 + t) + 0.5 * g * (1.0 - t * t) * GELU_C * (1.0 + 3.0 * GELU_A * g * g);
    (value, slope)
}

impl CustomOp2 for GeluGate {
    fn name(&self) -> &'static str {
        "gelu-gate"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (g, u) = slices((s1, l1), (s2, l2), "gelu-gate")?;
        let out = g
            .par_iter()
            .zip(u.par_iter())
            .map(|(&g, &u)| gelu_parts(g).0 * u)
            .collect();
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
    fn bwd(
        &self,
        g: &Tensor,
        u: &Tensor,
        _: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let dg = g.apply_op3_no_bwd(u, &grad, &GeluGateBwd { wrt_gate: true })?;
        let du = g.apply_op3_no_bwd(u, &grad, &GeluGateBwd { wrt_gate: false })?;
        Ok((Some(dg), Some(du)))
    }
}

/// ∂/∂g = gelu'(g)·u·grad, ∂/∂u = gelu(g)·grad.
struct GeluGateBwd {
    wrt_gate: bool,
}

impl candle_core::CustomOp3 for GeluGateBwd {
    fn name(&self) -> &'static str {
        "gelu-gate-bwd"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (g, u) = slices((s1, l1), (s2, l2), "gelu-gate-bwd")?;
        let d = slice(s3, l3, "gelu-gate-bwd")?;
        let out = g
            .par_iter()
            .zip(u.par_iter())
            .zip(d.par_iter())
            .map(|((&g, &u), &d)| {
                let (value, slope) = gelu_parts(g);
                if self.wrt_gate {
                    slope * u * d
                } else {
                    value * d
                }
            })
            .collect();
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// NeoX rotary embedding of `x` [n·heads, hd] at positions 0..n.
fn apply_rope(
    x: &Tensor,
    table: &Arc<(Vec<f32>, Vec<f32>)>,
    pos: &Arc<Vec<usize>>,
    heads: usize,
    hd: usize,
) -> R<Tensor> {
    x.contiguous()
        .and_then(|x| x.apply_op1(Rope::new(table, pos, heads, hd, false)))
        .map_err(err)
}

#[derive(Clone)]
struct Rope {
    table: Arc<(Vec<f32>, Vec<f32>)>,
    heads: usize,
    hd: usize,
    /// Position of each token (rows are token-major: token r / heads).
    pos: Arc<Vec<usize>>,
    /// Rotate by −θ: the backward pass (a rotation's transpose is its inverse).
    inverse: bool,
}

impl Rope {
    fn new(
        table: &Arc<(Vec<f32>, Vec<f32>)>,
        pos: &Arc<Vec<usize>>,
        heads: usize,
        hd: usize,
        inverse: bool,
    ) -> Self {
        Rope {
            table: table.clone(),
            heads,
            hd,
            pos: pos.clone(),
            inverse,
        }
    }
}

impl CustomOp1 for Rope {
    fn name(&self) -> &'static str {
        "rope"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = slice(s, l, "rope")?;
        let (hd, half) = (self.hd, self.hd / 2);
        if x.len() != self.pos.len() * self.heads * hd {
            candle_core::bail!(
                "rope: {} values for {}×{}×{hd}",
                x.len(),
                self.pos.len(),
                self.heads
            )
        }
        let (cos, sin) = (&self.table.0, &self.table.1);
        let sign = if self.inverse { -1.0 } else { 1.0 };
        let mut out = vec![0f32; x.len()];
        x.par_chunks_exact(hd)
            .zip(out.par_chunks_exact_mut(hd))
            .enumerate()
            .for_each(|(r, (row, o))| {
                let p = self.pos[r / self.heads];
                for i in 0..half {
                    let (c, s) = (cos[p * half + i], sign * sin[p * half + i]);
                    let (a, b) = (row[i], row[i + half]);
                    o[i] = a * c - b * s;
                    o[i + half] = b * c + a * s;
                }
            });
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
    fn bwd(&self, _: &Tensor, _: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let inv = Rope {
            inverse: !self.inverse,
            ..self.clone()
        };
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(&inv)?))
    }
}

/// Softmax over the last dimension of scores [n·heads, n] where row `r` is query token
/// `i = r / heads`, with key `j` visible iff it is in the same packed sequence (`j ≥ starts[i]`),
/// `j ≤ i` and `i − j < window` (llama.cpp's masks).
#[derive(Clone)]
struct CausalSoftmax {
    starts: Arc<Vec<usize>>,
    heads: usize,
    window: usize,
}

impl CustomOp1 for CausalSoftmax {
    fn name(&self) -> &'static str {
        "causal-softmax"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = slice(s, l, "causal-softmax")?;
        let n = self.starts.len();
        let mut out = vec![0f32; x.len()];
        x.par_chunks_exact(n)
            .zip(out.par_chunks_exact_mut(n))
            .enumerate()
            .for_each(|(r, (row, o))| {
                let i = r / self.heads;
                let lo = (i + 1).saturating_sub(self.window).max(self.starts[i]);
                let max = row[lo..=i]
                    .iter()
                    .copied()
                    .fold(f32::NEG_INFINITY, f32::max);
                let mut sum = 0f32;
                for j in lo..=i {
                    let e = (row[j] - max).exp();
                    o[j] = e;
                    sum += e;
                }
                for v in &mut o[lo..=i] {
                    *v /= sum;
                }
            });
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
    fn bwd(&self, _: &Tensor, res: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        backward(
            res,
            grad,
            SoftmaxBwd {
                n: self.starts.len(),
            },
        )
    }
}

/// dx = y·(g − Σ g·y) per row.
struct SoftmaxBwd {
    n: usize,
}

impl CustomOp2 for SoftmaxBwd {
    fn name(&self) -> &'static str {
        "softmax-bwd"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (y, g) = slices((s1, l1), (s2, l2), "softmax-bwd")?;
        let n = self.n;
        let mut out = vec![0f32; y.len()];
        y.par_chunks_exact(n)
            .zip(g.par_chunks_exact(n))
            .zip(out.par_chunks_exact_mut(n))
            .for_each(|((yr, gr), o)| {
                let dot: f32 = yr.iter().zip(gr).map(|(a, b)| a * b).sum();
                for ((o, &y), &g) in o.iter_mut().zip(yr).zip(gr) {
                    *o = y * (g - dot);
                }
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// Summed cross-entropy of logits [m, V] against `targets` (indices into V); its backward is
/// `softmax − onehot` per row. Returns a scalar tensor.
pub fn cross_entropy(logits: &Tensor, targets: &[u32]) -> R<Tensor> {
    let logits = logits.contiguous().map_err(err)?;
    let per_row = logits
        .apply_op1(CrossEntropy {
            targets: Arc::new(targets.to_vec()),
        })
        .map_err(err)?;
    per_row.sum_all().map_err(err)
}

#[derive(Clone)]
struct CrossEntropy {
    targets: Arc<Vec<u32>>,
}

impl CrossEntropy {
    fn lse(row: &[f32]) -> f32 {
        let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        max + row.iter().map(|&v| (v - max).exp()).sum::<f32>().ln()
    }
}

impl CustomOp1 for CrossEntropy {
    fn name(&self) -> &'static str {
        "cross-entropy"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = slice(s, l, "cross-entropy")?;
        let (m, v) = l.shape().dims2()?;
        if m != self.targets.len() {
            candle_core::bail!("cross-entropy: {m} rows for {} targets", self.targets.len())
        }
        let out = x
            .par_chunks_exact(v)
            .zip(self.targets.par_iter())
            .map(|(row, &t)| Self::lse(row) - row[t as usize])
            .collect();
        Ok((CpuStorage::F32(out), Shape::from(m)))
    }
    fn bwd(&self, arg: &Tensor, _: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        backward(arg, grad, CrossEntropyBwd(self.clone()))
    }
}

struct CrossEntropyBwd(CrossEntropy);

impl CustomOp2 for CrossEntropyBwd {
    fn name(&self) -> &'static str {
        "cross-entropy-bwd"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (x, g) = slices((s1, l1), (s2, l2), "cross-entropy-bwd")?;
        let (_, v) = l1.shape().dims2()?;
        let mut out = vec![0f32; x.len()];
        x.par_chunks_exact(v)
            .zip(out.par_chunks_exact_mut(v))
            .zip(self.0.targets.par_iter())
            .zip(g.par_iter())
            .for_each(|(((row, o), &t), &g)| {
                let lse = CrossEntropy::lse(row);
                for (o, &x) in o.iter_mut().zip(row) {
                    *o = g * (x - lse).exp();
                }
                o[t as usize] -= g;
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// Log-softmax of each row of `logits` [m, V], as plain vectors.
pub fn log_softmax_rows(logits: &Tensor) -> R<Vec<Vec<f32>>> {
    let rows = logits.to_vec2::<f32>().map_err(err)?;
    Ok(rows
        .into_iter()
        .map(|row| {
            let lse = CrossEntropy::lse(&row);
            row.into_iter().map(|v| v - lse).collect()
        })
        .collect())
}

// ---- training step with a hand-written backward pass ------------------------------------------

/// What the forward pass keeps of one block for the backward pass.
struct Saved {
    x_in: Tensor,
    h1: Tensor,
    /// Queries [n·heads, hd] and keys [n, hd] before their norms, after RoPE (queries scaled).
    q_pre: Tensor,
    k_pre: Tensor,
    q: Tensor,
    k: Tensor,
    v: Tensor,
    p: Tensor,
    o: Tensor,
    a: Tensor,
    x_mid: Tensor,
    h2: Tensor,
    g: Tensor,
    u: Tensor,
    m: Tensor,
    d: Tensor,
    /// `s·x·Aᵀ` [n, rank] of each LoRA pair of the block.
    t: BTreeMap<Target, Tensor>,
}

fn no_bwd1<O: CustomOp1>(x: &Tensor, op: &O) -> R<Tensor> {
    x.contiguous()
        .and_then(|x| x.apply_op1_no_bwd(op))
        .map_err(err)
}

fn no_bwd2<O: CustomOp2>(x: &Tensor, y: &Tensor, op: &O) -> R<Tensor> {
    let (x, y) = (x.contiguous().map_err(err)?, y.contiguous().map_err(err)?);
    x.apply_op2_no_bwd(&y, op).map_err(err)
}

impl Base {
    /// One pack's summed completion loss and, by a hand-written backward pass, its gradient
    /// times `scale` for every LoRA tensor (in `Lora::vars` order). The same numbers as
    /// `forward_pack` + `cross_entropy` + autograd (a test compares them), without the graph:
    /// candle's backward allocates and adds a zero tensor for every edge, which was two thirds
    /// of a training step.
    pub fn train_pack(
        &self,
        lora: &Lora,
        pack: &Pack,
        targets: &[u32],
        scale: f64,
        vocab: Option<&Tensor>,
    ) -> R<(f64, Vec<Tensor>)> {
        let cfg = &self.cfg;
        let (tokens, at) = (&pack.tokens, &pack.at);
        let n = tokens.len();
        if n == 0 || pack.pos.iter().any(|&p| p >= MAX_POS) || at.iter().any(|&i| i >= n) {
            anyhow::bail!("cannot run {n} tokens with outputs at {at:?}");
        }
        let starts = Arc::new(pack.start.clone());
        let pos = Arc::new(pack.pos.clone());
        let dev = Device::Cpu;
        let (hd, nh) = (cfg.head_dim, cfg.n_head);
        let qscale = 1.0 / (hd as f64).sqrt();
        let pair = |li: usize, t: Target| {
            lora.pairs
                .get(&(li, t))
                .map(|(a, b)| (a.as_tensor().detach(), b.as_tensor().detach()))
        };
        let s = lora.scale();
        // x·Wᵀ + (s·x·Aᵀ)·Bᵀ, keeping s·x·Aᵀ.
        let lin = |x: &Tensor,
                   w: &Tensor,
                   li: usize,
                   t: Target,
                   keep: &mut BTreeMap<Target, Tensor>|
         -> R<Tensor> {
            let y = x.matmul(&w.t().map_err(err)?).map_err(err)?;
            match pair(li, t) {
                None => Ok(y),
                Some((a, b)) => {
                    let inner = x
                        .matmul(&a.t().map_err(err)?)
                        .and_then(|v| v.affine(s, 0.0))
                        .map_err(err)?;
                    let y = (y + inner.matmul(&b.t().map_err(err)?).map_err(err)?).map_err(err)?;
                    keep.insert(t, inner);
                    Ok(y)
                }
            }
        };
        let ids = Tensor::new(tokens.as_slice(), &dev).map_err(err)?;
        let mut x = self
            .embd
            .index_select(&ids, 0)
            .and_then(|e| e.affine((cfg.n_embd as f64).sqrt(), 0.0))
            .map_err(err)?;
        let mut saved = Vec::with_capacity(self.blocks.len());
        for (li, b) in self.blocks.iter().enumerate() {
            let swa = cfg.is_swa(li);
            let rope = &self.rope[usize::from(swa)];
            let rope_op = |heads: usize| Rope::new(rope, &pos, heads, hd, false);
            let mut t = BTreeMap::new();
            let h1 = no_bwd1(&x, &b.attn_norm.clone())?;
            let q_pre = lin(&h1, &b.w[&Target::Q], li, Target::Q, &mut t)?
                .reshape((n * nh, hd))
                .map_err(err)?;
            let k_pre = lin(&h1, &b.w[&Target::K], li, Target::K, &mut t)?;
            let v = lin(&h1, &b.w[&Target::V], li, Target::V, &mut t)?;
            let q = no_bwd1(&no_bwd1(&q_pre, &b.q_norm.clone())?, &rope_op(nh))?
                .affine(qscale, 0.0)
                .map_err(err)?;
            let k = no_bwd1(&no_bwd1(&k_pre, &b.k_norm.clone())?, &rope_op(1))?;
            let window = if swa { cfg.window } else { usize::MAX };
            let softmax = CausalSoftmax {
                starts: starts.clone(),
                heads: nh,
                window,
            };
            let p = no_bwd1(&q.matmul(&k.t().map_err(err)?).map_err(err)?, &softmax)?;
            let o = p
                .matmul(&v)
                .and_then(|o| o.reshape((n, nh * hd)))
                .map_err(err)?;
            let a = lin(&o, &b.w[&Target::O], li, Target::O, &mut t)?;
            let x_mid = (&x + no_bwd1(&a, &b.post_attn_norm.clone())?).map_err(err)?;
            let h2 = no_bwd1(&x_mid, &b.ffn_norm.clone())?;
            let g = lin(&h2, &b.w[&Target::Gate], li, Target::Gate, &mut t)?;
            let u = lin(&h2, &b.w[&Target::Up], li, Target::Up, &mut t)?;
            let m = no_bwd2(&g, &u, &GeluGate)?;
            let d = lin(&m, &b.w[&Target::Down], li, Target::Down, &mut t)?;
            let x_out = (&x_mid + no_bwd1(&d, &b.post_ffw_norm.clone())?).map_err(err)?;
            saved.push(Saved {
                x_in: x,
                h1,
                q_pre,
                k_pre,
                q,
                k,
                v,
                p,
                o,
                a,
                x_mid,
                h2,
                g,
                u,
                m,
                d,
                t,
            });
            x = x_out;
        }
        // The loss at the completion positions.
        let idx: Vec<u32> = at.iter().map(|&i| i as u32).collect();
        let idx = Tensor::new(idx.as_slice(), &dev).map_err(err)?;
        let h = x.index_select(&idx, 0).map_err(err)?;
        let hn = no_bwd1(&h, &self.out_norm)?;
        let out = vocab.unwrap_or(&self.embd);
        let logits = hn.matmul(&out.t().map_err(err)?).map_err(err)?;
        let ce = CrossEntropy {
            targets: Arc::new(targets.to_vec()),
        };
        let loss: f64 = no_bwd1(&logits, &ce)?
            .to_vec1::<f32>()
            .map_err(err)?
            .iter()
            .map(|&v| v as f64)
            .sum();
        let ones = Tensor::full(scale as f32, targets.len(), &dev).map_err(err)?;
        let dlogits = no_bwd2(&logits, &ones, &CrossEntropyBwd(ce))?;
        let dh = no_bwd2(
            &h,
            &dlogits.matmul(out).map_err(err)?,
            &RmsNormBwd(self.out_norm.clone()),
        )?;
        let mut dx = Tensor::zeros((n, cfg.n_embd), DType::F32, &dev)
            .and_then(|z| z.index_add(&idx, &dh, 0))
            .map_err(err)?;
        // Back through the blocks.
        let mut grads: BTreeMap<(usize, Target), (Tensor, Tensor)> = BTreeMap::new();
        for (li, (b, sv)) in self.blocks.iter().zip(saved).enumerate().rev() {
            let swa = cfg.is_swa(li);
            let rope = &self.rope[usize::from(swa)];
            let rope_inv = |heads: usize| Rope::new(rope, &pos, heads, hd, true);
            // dx = dy·W (+ s·(dy·B)·A), and the pair's gradients.
            let mut lin_bwd = |dy: &Tensor, x: &Tensor, t: Target| -> R<Tensor> {
                let w = &b.w[&t];
                let mut dx = dy.matmul(w).map_err(err)?;
                if let (Some((a, bm)), Some(inner)) = (pair(li, t), sv.t.get(&t)) {
                    let e = dy.matmul(&bm).map_err(err)?;
                    let db = dy.t().and_then(|d| d.matmul(inner)).map_err(err)?;
                    let da = e
                        .t()
                        .and_then(|e| e.matmul(x))
                        .and_then(|v| v.affine(s, 0.0))
                        .map_err(err)?;
                    dx = (dx + e.matmul(&a).and_then(|v| v.affine(s, 0.0)).map_err(err)?)
                        .map_err(err)?;
                    grads.insert((li, t), (da, db));
                }
                Ok(dx)
            };
            let dd = no_bwd2(&sv.d, &dx, &RmsNormBwd(b.post_ffw_norm.clone()))?;
            let dm = lin_bwd(&dd, &sv.m, Target::Down)?;
            let dg =
                sv.g.apply_op3_no_bwd(&sv.u, &dm, &GeluGateBwd { wrt_gate: true })
                    .map_err(err)?;
            let du =
                sv.g.apply_op3_no_bwd(&sv.u, &dm, &GeluGateBwd { wrt_gate: false })
                    .map_err(err)?;
            let dh2 = (lin_bwd(&dg, &sv.h2, Target::Gate)? + lin_bwd(&du, &sv.h2, Target::Up)?)
                .map_err(err)?;
            let dx_mid =
                (&dx + no_bwd2(&sv.x_mid, &dh2, &RmsNormBwd(b.ffn_norm.clone()))?).map_err(err)?;
            let da = no_bwd2(&sv.a, &dx_mid, &RmsNormBwd(b.post_attn_norm.clone()))?;
            let d_o = lin_bwd(&da, &sv.o, Target::O)?
                .reshape((n * nh, hd))
                .map_err(err)?;
            let dp = d_o.matmul(&sv.v.t().map_err(err)?).map_err(err)?;
            let dv = sv.p.t().and_then(|p| p.matmul(&d_o)).map_err(err)?;
            let ds = no_bwd2(&sv.p, &dp, &SoftmaxBwd { n })?;
            let dq = ds
                .matmul(&sv.k)
                .and_then(|v| v.affine(qscale, 0.0))
                .map_err(err)?;
            let dk = ds.t().and_then(|d| d.matmul(&sv.q)).map_err(err)?;
            let dq_pre = no_bwd2(
                &sv.q_pre,
                &no_bwd1(&dq, &rope_inv(nh))?,
                &RmsNormBwd(b.q_norm.clone()),
            )?
            .reshape((n, nh * hd))
            .map_err(err)?;
            let dk_pre = no_bwd2(
                &sv.k_pre,
                &no_bwd1(&dk, &rope_inv(1))?,
                &RmsNormBwd(b.k_norm.clone()),
            )?;
            let dh1 = (lin_bwd(&dq_pre, &sv.h1, Target::Q)?
                + lin_bwd(&dk_pre, &sv.h1, Target::K)?
                + lin_bwd(&dv, &sv.h1, Target::V)?)
            .map_err(err)?;
            dx = (dx_mid + no_bwd2(&sv.x_in, &dh1, &RmsNormBwd(b.attn_norm.clone()))?)
                .map_err(err)?;
        }
        let mut out = Vec::new();
        for (key, (a, bm)) in &lora.pairs {
            match grads.remove(key) {
                Some((da, db)) => out.extend([da, db]),
                None => out.extend([a.zeros_like().map_err(err)?, bm.zeros_like().map_err(err)?]),
            }
        }
        Ok((loss, out))
    }
}
