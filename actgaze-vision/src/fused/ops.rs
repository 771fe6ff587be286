//! The fused ops on `Flex` and on `Autodiff<Flex>`: forward kernels from [`super::cpu`] and
//! burn-flex's matmuls, and one hand-written [`Backward`] per op.
//!
//! Outputs are built with `FlexTensor::from_data`, which adopts the vector without the zeroing
//! and re-alignment copy a built-in op's output pays.

use std::sync::Arc;

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::ops::FloatTensorOps;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Flex, TensorMetadata};
use burn::tensor::{Shape, TensorData};

use super::AdFlex;
use super::cpu;

fn values(t: FlexTensor) -> Vec<f32> {
    t.into_data()
        .try_into_vec::<f32>()
        .expect("the fused kernels run on f32 tensors")
}

fn numel(t: &FlexTensor) -> usize {
    t.shape().num_elements()
}

/// `t` as a contiguous tensor (a copy only when it is a strided view).
fn contiguous(t: FlexTensor) -> FlexTensor {
    if t.is_contiguous() {
        t
    } else {
        t.to_contiguous()
    }
}

/// The elements of a contiguous tensor, borrowed.
fn read(t: &FlexTensor) -> &[f32] {
    t.as_slice::<f32>()
        .expect("a contiguous f32 tensor (the fused kernels run on f32)")
}

/// `t` uniquely owned, contiguous and exactly its elements, so that a kernel may write its
/// storage in place ([`write`]); copied only when it is not already (a matmul's fresh output is).
fn owned(t: FlexTensor) -> FlexTensor {
    let exact = |t: &FlexTensor| {
        t.is_contiguous()
            && t.layout().start_offset() == 0
            && t.bytes().len() == numel(t) * std::mem::size_of::<f32>()
    };
    if t.is_unique() && exact(&t) {
        return t;
    }
    let t = contiguous(t);
    if t.is_unique() && exact(&t) {
        return t;
    }
    let shape = t.shape();
    from_values(read(&t).to_vec(), shape)
}

/// The storage of an [`owned`] tensor, mutably.
fn write(t: &mut FlexTensor) -> &mut [f32] {
    t.try_storage_mut::<f32>()
        .expect("an owned tensor (see `owned`)")
}

fn from_values(values: Vec<f32>, shape: Shape) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape))
}

fn dims4(t: &FlexTensor) -> [usize; 4] {
    let s = t.shape();
    [s[0], s[1], s[2], s[3]]
}

fn matmul(a: FlexTensor, b: FlexTensor) -> FlexTensor {
    Flex::float_matmul(a, b)
}

fn transposed(t: FlexTensor) -> FlexTensor {
    Flex::float_swap_dims(t, 2, 3)
}

// ---------------------------------------------------------------------------------------------
// GELU
// ---------------------------------------------------------------------------------------------

pub(super) fn gelu_flex(x: FlexTensor) -> FlexTensor {
    let shape = x.shape();
    let x = contiguous(x);
    let mut y = vec![0.0; numel(&x)];
    cpu::gelu_forward(read(&x), &mut y);
    from_values(y, shape)
}

#[derive(Debug)]
struct GeluBackward;

impl Backward<Flex, 1> for GeluBackward {
    type State = FlexTensor;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [parent] = ops.parents;
        let dy = grads.consume::<Flex>(&ops.node);
        if let Some(parent) = parent {
            let x = contiguous(ops.state);
            let mut dx = owned(dy);
            cpu::gelu_backward(read(&x), write(&mut dx));
            grads.register::<Flex>(parent.id, dx);
        }
    }
}

pub(super) fn gelu_autodiff(x: FloatTensor<AdFlex>) -> FloatTensor<AdFlex> {
    match GeluBackward
        .prepare::<NoCheckpointing>([x.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => {
            let input = x.primitive().clone();
            prep.finish(input.clone(), gelu_flex(input))
        }
        OpsKind::UnTracked(prep) => prep.finish(gelu_flex(x.into_primitive())),
    }
}

// ---------------------------------------------------------------------------------------------
// LayerNorm
// ---------------------------------------------------------------------------------------------

fn layer_norm_parts(
    x: FlexTensor,
    gamma: &[f32],
    beta: &[f32],
) -> (FlexTensor, FlexTensor, cpu::RowStats) {
    let shape = x.shape();
    let x = contiguous(x);
    let mut y = vec![0.0; numel(&x)];
    let stats = cpu::layer_norm_forward(read(&x), gamma, beta, super::LAYER_NORM_EPS, &mut y);
    (from_values(y, shape), x, stats)
}

pub(super) fn layer_norm_flex(x: FlexTensor, gamma: FlexTensor, beta: FlexTensor) -> FlexTensor {
    layer_norm_parts(x, &values(gamma), &values(beta)).0
}

#[derive(Debug, Clone)]
struct LayerNormState {
    x: FlexTensor,
    gamma: Arc<Vec<f32>>,
    stats: Arc<cpu::RowStats>,
}

#[derive(Debug)]
struct LayerNormBackward;

impl Backward<Flex, 3> for LayerNormBackward {
    type State = LayerNormState;

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [px, pg, pb] = ops.parents;
        let mut dx = owned(grads.consume::<Flex>(&ops.node));
        let s = ops.state;
        let (dg, db) = cpu::layer_norm_backward(read(&s.x), &s.gamma, &s.stats, write(&mut dx));
        let d = s.gamma.len();
        if let Some(p) = px {
            grads.register::<Flex>(p.id, dx);
        }
        if let Some(p) = pg {
            grads.register::<Flex>(p.id, from_values(dg, Shape::new([d])));
        }
        if let Some(p) = pb {
            grads.register::<Flex>(p.id, from_values(db, Shape::new([d])));
        }
    }
}

pub(super) fn layer_norm_autodiff(
    x: FloatTensor<AdFlex>,
    gamma: FloatTensor<AdFlex>,
    beta: FloatTensor<AdFlex>,
) -> FloatTensor<AdFlex> {
    let g = values(gamma.primitive().clone());
    let b = values(beta.primitive().clone());
    match LayerNormBackward
        .prepare::<NoCheckpointing>([x.node(), gamma.node(), beta.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => {
            let (y, x, stats) = layer_norm_parts(x.primitive().clone(), &g, &b);
            let state = LayerNormState {
                x,
                gamma: Arc::new(g),
                stats: Arc::new(stats),
            };
            prep.finish(state, y)
        }
        OpsKind::UnTracked(prep) => prep.finish(layer_norm_parts(x.into_primitive(), &g, &b).0),
    }
}

// ---------------------------------------------------------------------------------------------
// Softmax over the last dimension
// ---------------------------------------------------------------------------------------------

fn softmax_flex(x: FlexTensor) -> FlexTensor {
    let shape = x.shape();
    let len = shape[shape.num_dims() - 1];
    let mut p = owned(x);
    cpu::softmax_rows(write(&mut p), len);
    p
}

#[derive(Debug)]
struct SoftmaxBackward;

impl Backward<Flex, 1> for SoftmaxBackward {
    type State = FlexTensor;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [parent] = ops.parents;
        let dy = grads.consume::<Flex>(&ops.node);
        if let Some(parent) = parent {
            let shape = dy.shape();
            let len = shape[shape.num_dims() - 1];
            let p = contiguous(ops.state);
            let mut g = owned(dy);
            cpu::softmax_backward_rows(read(&p), write(&mut g), len);
            grads.register::<Flex>(parent.id, g);
        }
    }
}

pub(super) fn softmax_autodiff(x: FloatTensor<AdFlex>) -> FloatTensor<AdFlex> {
    match SoftmaxBackward
        .prepare::<NoCheckpointing>([x.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => {
            let p = softmax_flex(x.primitive().clone());
            prep.finish(p.clone(), p)
        }
        OpsKind::UnTracked(prep) => prep.finish(softmax_flex(x.into_primitive())),
    }
}

// ---------------------------------------------------------------------------------------------
// Scaled dot-product attention
// ---------------------------------------------------------------------------------------------

/// What attention's backward keeps: the inputs (shared, not copied), the output and each query
/// row's softmax maximum and normalizer. No `[.., n, n_keys]` tensor.
#[derive(Debug, Clone)]
struct AttentionState {
    q: FlexTensor,
    k: FlexTensor,
    v: FlexTensor,
    out: FlexTensor,
    rows: Arc<Vec<cpu::RowSoftmax>>,
    bias: Option<Arc<Vec<f32>>>,
}

#[derive(Debug)]
struct AttentionBackward;

fn scale_of(dk: usize) -> f32 {
    1.0 / (dk as f32).sqrt()
}

/// The output and the row log-sum-exps.
fn attention_forward(
    q: &FlexTensor,
    k: &FlexTensor,
    v: &FlexTensor,
    bias: Option<&[f32]>,
) -> (FlexTensor, Vec<cpu::RowSoftmax>) {
    let [_, h, n, dk] = dims4(q);
    let m = dims4(k)[2];
    let mut p = owned(matmul(q.clone(), transposed(k.clone())));
    let rows = cpu::attention_probs(write(&mut p), m, scale_of(dk), bias, h * n);
    (matmul(p, v.clone()), rows)
}

/// The gradients of the queries, keys and values (each `[b, h, n, dk]`) given the output's,
/// `d_out`, from the inputs, the output and its row statistics.
fn attention_grads(
    [q, k, v]: [&FlexTensor; 3],
    out: &FlexTensor,
    rows: &[cpu::RowSoftmax],
    bias: Option<&[f32]>,
    d_out: FlexTensor,
) -> [FlexTensor; 3] {
    let [_, h, n, dk] = dims4(q);
    let m = dims4(k)[2];
    let d_out = contiguous(d_out);
    let mut probs = owned(matmul(q.clone(), transposed(k.clone())));
    let mut ds = owned(matmul(d_out.clone(), transposed(v.clone())));
    let delta = cpu::row_dots(read(&d_out), read(&contiguous(out.clone())), dk);
    cpu::attention_backward_rows(
        write(&mut probs),
        write(&mut ds),
        rows,
        &delta,
        m,
        scale_of(dk),
        bias,
        h * n,
    );
    let dv = matmul(transposed(probs), d_out);
    let dq = matmul(ds.clone(), k.clone());
    let dk = matmul(transposed(ds), q.clone());
    [dq, dk, dv]
}

impl Backward<Flex, 3> for AttentionBackward {
    type State = AttentionState;

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let d_out = grads.consume::<Flex>(&ops.node);
        let st = ops.state;
        let bias = st.bias.as_deref().map(Vec::as_slice);
        let grads_qkv = attention_grads([&st.q, &st.k, &st.v], &st.out, &st.rows, bias, d_out);
        for (parent, g) in ops.parents.into_iter().zip(grads_qkv) {
            if let Some(p) = parent {
                grads.register::<Flex>(p.id, g);
            }
        }
    }
}

/// Attention on burn-flex without autodiff: [`attention_forward`]'s output.
pub(super) fn attention_flex(
    q: FlexTensor,
    k: FlexTensor,
    v: FlexTensor,
    bias: Option<Vec<f32>>,
) -> FlexTensor {
    attention_forward(&q, &k, &v, bias.as_deref()).0
}

pub(super) fn attention_autodiff(
    q: FloatTensor<AdFlex>,
    k: FloatTensor<AdFlex>,
    v: FloatTensor<AdFlex>,
    bias: Option<Vec<f32>>,
) -> FloatTensor<AdFlex> {
    match AttentionBackward
        .prepare::<NoCheckpointing>([q.node(), k.node(), v.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => {
            let (qp, kp, vp) = (
                q.primitive().clone(),
                k.primitive().clone(),
                v.primitive().clone(),
            );
            let (out, rows) = attention_forward(&qp, &kp, &vp, bias.as_deref());
            let state = AttentionState {
                q: qp,
                k: kp,
                v: vp,
                out: out.clone(),
                rows: Arc::new(rows),
                bias: bias.map(Arc::new),
            };
            prep.finish(state, out)
        }
        OpsKind::UnTracked(prep) => {
            let out =
                attention_forward(q.primitive(), k.primitive(), v.primitive(), bias.as_deref()).0;
            prep.finish(out)
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Attention on a packed projection: `[b, n, 3, h, dk]` in, `[b, n, h * dk]` out
// ---------------------------------------------------------------------------------------------

/// Batch elements per chunk of the packed op: one chunk's `[c, h, n, n_keys]` score buffer is
/// about 2 MiB, so it stays in cache and the allocator hands the same memory back to the next
/// chunk, where a whole batch's (48 MiB at the quick preset) went to fresh, page-faulted memory
/// and was zeroed and copied by every matmul that wrote it.
fn chunk_of(h: usize, n: usize) -> usize {
    const SCORE_BYTES: usize = 2 << 20;
    (SCORE_BYTES / (h * n * n * std::mem::size_of::<f32>()).max(1)).max(1)
}

/// The shape `[b, n, heads, dk]` of a packed `[b, n, 3 * heads * dk]` projection.
fn packed_dims(qkv: &FlexTensor, heads: usize) -> [usize; 4] {
    let s = qkv.shape();
    [s[0], s[1], heads, s[2] / (3 * heads)]
}

/// Part `part` of `parts` of batch elements `b0..b0 + cb` of the packed `x` (`[b, n, parts, h,
/// dk]`), as `[cb, h, n, dk]`.
fn heads_of(
    x: &[f32],
    [_, n, h, dk]: [usize; 4],
    (b0, cb): (usize, usize),
    parts: usize,
    part: usize,
) -> FlexTensor {
    let row = n * parts * h * dk;
    let sub = &x[b0 * row..(b0 + cb) * row];
    from_values(
        cpu::heads_first(sub, [cb, n, h, dk], parts, part),
        Shape::new([cb, h, n, dk]),
    )
}

/// The chunks `(first batch element, count)` of a batch of `b`.
fn chunks(b: usize, c: usize) -> impl Iterator<Item = (usize, usize)> {
    (0..b).step_by(c).map(move |b0| (b0, c.min(b - b0)))
}

/// The output `[b, n, h * dk]` and the row statistics (`[b, h, n]`) of a packed projection.
fn packed_forward(
    qkv: &FlexTensor,
    dims @ [b, n, h, dk]: [usize; 4],
    bias: Option<&[f32]>,
) -> (FlexTensor, Vec<cpu::RowSoftmax>) {
    let x = read(qkv);
    let mut out = vec![0.0; b * n * h * dk];
    let mut rows = Vec::with_capacity(b * h * n);
    for (b0, cb) in chunks(b, chunk_of(h, n)) {
        let [q, k, v] = [0, 1, 2].map(|p| heads_of(x, dims, (b0, cb), 3, p));
        let bias = bias.map(|m| &m[b0 * n..(b0 + cb) * n]);
        let (o, r) = attention_forward(&q, &k, &v, bias);
        rows.extend(r);
        let o = contiguous(o);
        let dst = &mut out[b0 * n * h * dk..(b0 + cb) * n * h * dk];
        cpu::heads_last_into(&[read(&o)], [cb, n, h, dk], dst);
    }
    (from_values(out, Shape::new([b, n, h * dk])), rows)
}

/// What the packed op's backward keeps: its input and output (shared, not copied) and the row
/// statistics; the heads are split again, one chunk at a time.
#[derive(Debug, Clone)]
struct PackedAttentionState {
    qkv: FlexTensor,
    out: FlexTensor,
    rows: Arc<Vec<cpu::RowSoftmax>>,
    bias: Option<Arc<Vec<f32>>>,
    dims: [usize; 4],
}

#[derive(Debug)]
struct PackedAttentionBackward;

impl Backward<Flex, 1> for PackedAttentionBackward {
    type State = PackedAttentionState;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [parent] = ops.parents;
        let d_out = contiguous(grads.consume::<Flex>(&ops.node));
        let Some(parent) = parent else { return };
        let st = ops.state;
        let dims @ [b, n, h, dk] = st.dims;
        let (x, out, d_out) = (read(&st.qkv), read(&st.out), read(&d_out));
        let mut d_qkv = vec![0.0; b * n * 3 * h * dk];
        for (b0, cb) in chunks(b, chunk_of(h, n)) {
            let [q, k, v] = [0, 1, 2].map(|p| heads_of(x, dims, (b0, cb), 3, p));
            let o = heads_of(out, dims, (b0, cb), 1, 0);
            let d_o = heads_of(d_out, dims, (b0, cb), 1, 0);
            let rows = &st.rows[b0 * h * n..(b0 + cb) * h * n];
            let bias = st.bias.as_deref().map(|m| &m[b0 * n..(b0 + cb) * n]);
            let g = attention_grads([&q, &k, &v], &o, rows, bias, d_o).map(contiguous);
            let dst = &mut d_qkv[b0 * n * 3 * h * dk..(b0 + cb) * n * 3 * h * dk];
            cpu::heads_last_into(
                &[read(&g[0]), read(&g[1]), read(&g[2])],
                [cb, n, h, dk],
                dst,
            );
        }
        grads.register::<Flex>(
            parent.id,
            from_values(d_qkv, Shape::new([b, n, 3 * h * dk])),
        );
    }
}

/// Attention of a packed projection on burn-flex without autodiff.
pub(super) fn attention_packed_flex(
    qkv: FlexTensor,
    heads: usize,
    bias: Option<Vec<f32>>,
) -> FlexTensor {
    let qkv = contiguous(qkv);
    packed_forward(&qkv, packed_dims(&qkv, heads), bias.as_deref()).0
}

pub(super) fn attention_packed_autodiff(
    qkv: FloatTensor<AdFlex>,
    heads: usize,
    bias: Option<Vec<f32>>,
) -> FloatTensor<AdFlex> {
    match PackedAttentionBackward
        .prepare::<NoCheckpointing>([qkv.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => {
            let qkv = contiguous(qkv.primitive().clone());
            let dims = packed_dims(&qkv, heads);
            let (out, rows) = packed_forward(&qkv, dims, bias.as_deref());
            let state = PackedAttentionState {
                qkv,
                out: out.clone(),
                rows: Arc::new(rows),
                bias: bias.map(Arc::new),
                dims,
            };
            prep.finish(state, out)
        }
        OpsKind::UnTracked(prep) => {
            prep.finish(attention_packed_flex(qkv.into_primitive(), heads, bias))
        }
    }
}
