//! Tiny-config tests of the masks and heads: each pins a property SPEC.md §1 names, and each
//! compares outputs bit for bit, because a mask that leaks leaks by a little.

use burn::prelude::*;

use crate::{Inputs, Pdt, PdtConfig, RtgMode, TokenOrder};

const B: usize = 2;
const K: usize = 5;
const S: usize = 3;
const A: usize = 2;

/// The backend RNG is process-global: every test that initialises a model holds this, so
/// parallel tests never interleave their draws with the seeded one (mlp.rs's tests too).
pub(crate) static RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn tiny() -> (Pdt, Device) {
    tiny_in(TokenOrder::StateFirst)
}

fn tiny_in(order: TokenOrder) -> (Pdt, Device) {
    tiny_deep(order, 2)
}

fn tiny_deep(order: TokenOrder, n_layer: usize) -> (Pdt, Device) {
    let _guard = RNG.lock().unwrap_or_else(|e| e.into_inner());
    let device = Device::flex();
    let cfg = PdtConfig::new(S, A)
        .with_max_ep_len(50)
        .with_context(K)
        .with_embed_dim(8)
        .with_n_layer(n_layer)
        .with_n_head(2)
        .with_rtg_bins(7)
        .with_token_order(order);
    (cfg.init(&device), device)
}

/// Host-side inputs, so a test can change one value and rebuild.
#[derive(Clone)]
struct Raw {
    states: Vec<f32>,
    actions: Vec<f32>,
    rtg: Vec<f32>,
    timesteps: Vec<i64>,
    real: Vec<bool>,
}

impl Raw {
    fn new() -> Self {
        let wave = |n: usize, k: f32| {
            (0..n)
                .map(|i| ((i as f32 + k) * 0.7).sin())
                .collect::<Vec<_>>()
        };
        let mut real = vec![true; B * K];
        // The second sequence is left-padded by two steps.
        real[K] = false;
        real[K + 1] = false;
        Raw {
            states: wave(B * K * S, 0.0),
            actions: wave(B * K * A, 1.0),
            rtg: wave(B * K, 2.0),
            timesteps: (0..B * K).map(|i| (i % K) as i64 + 3).collect(),
            real,
        }
    }

    fn inputs(&self, device: &Device) -> Inputs {
        Inputs {
            states: Tensor::from_data(TensorData::new(self.states.clone(), [B, K, S]), device),
            actions: Tensor::from_data(TensorData::new(self.actions.clone(), [B, K, A]), device),
            rtg: Tensor::from_data(TensorData::new(self.rtg.clone(), [B, K, 1]), device),
            timesteps: Tensor::from_data(TensorData::new(self.timesteps.clone(), [B, K]), device),
            real: Tensor::from_data(TensorData::new(self.real.clone(), [B, K]), device),
            dropout: None,
        }
    }
}

/// `(action, rtg_logits)` per (sequence, timestep), as raw f32 bits (no logits without an RTG
/// head).
fn run(model: &Pdt, raw: &Raw, mode: RtgMode, device: &Device) -> (Vec<Vec<u32>>, Vec<Vec<u32>>) {
    let out = model.forward(raw.inputs(device), mode);
    let split = |t: Tensor<3>| {
        let [_, _, n] = t.dims();
        let v: Vec<f32> = t.into_data().try_to_vec().unwrap();
        v.chunks(n)
            .map(|c| c.iter().map(|x| x.to_bits()).collect())
            .collect::<Vec<Vec<u32>>>()
    };
    (
        split(out.action),
        out.rtg_logits.map(split).unwrap_or_default(),
    )
}

fn at(seq: usize, t: usize) -> usize {
    seq * K + t
}

#[test]
fn pretraining_outputs_ignore_every_rtg_input() {
    let (model, device) = tiny();
    let raw = Raw::new();
    let mut other = raw.clone();
    other
        .rtg
        .iter_mut()
        .enumerate()
        .for_each(|(i, r)| *r = i as f32 * 100.0 - 7.0);
    assert_eq!(
        run(&model, &raw, RtgMode::Masked, &device),
        run(&model, &other, RtgMode::Masked, &device)
    );
    // The same change is visible once rewards are unmasked: the test can fail.
    assert_ne!(
        run(&model, &raw, RtgMode::Visible, &device),
        run(&model, &other, RtgMode::Visible, &device)
    );
}

#[test]
fn later_tokens_never_change_earlier_outputs() {
    let (model, device) = tiny();
    let raw = Raw::new();
    for mode in [RtgMode::Masked, RtgMode::Visible] {
        let base = run(&model, &raw, mode, &device);
        for j in 1..K {
            let mut later = raw.clone();
            for x in &mut later.states[at(0, j) * S..at(0, j + 1) * S] {
                *x += 1.5;
            }
            for x in &mut later.actions[at(0, j) * A..at(0, j + 1) * A] {
                *x -= 0.5;
            }
            later.rtg[at(0, j)] += 3.0;
            let changed = run(&model, &later, mode, &device);
            for t in 0..j {
                assert_eq!(
                    base.0[at(0, t)],
                    changed.0[at(0, t)],
                    "{mode:?}: action at {t} saw step {j}"
                );
                assert_eq!(
                    base.1[at(0, t)],
                    changed.1[at(0, t)],
                    "{mode:?}: rtg at {t} saw step {j}"
                );
            }
            assert_ne!(
                base.0[at(0, j)],
                changed.0[at(0, j)],
                "step {j}'s own action must react"
            );
        }
    }
}

#[test]
fn padded_steps_do_not_leak_into_real_ones() {
    let (model, device) = tiny();
    let raw = Raw::new();
    let mut noisy = raw.clone();
    for t in 0..2 {
        let i = at(1, t);
        noisy.states[i * S..(i + 1) * S]
            .iter_mut()
            .for_each(|x| *x = 9.0);
        noisy.actions[i * A..(i + 1) * A]
            .iter_mut()
            .for_each(|x| *x = -9.0);
        noisy.rtg[i] = 42.0;
        noisy.timesteps[i] = 0;
    }
    for mode in [RtgMode::Masked, RtgMode::Visible] {
        let (a0, r0) = run(&model, &raw, mode, &device);
        let (a1, r1) = run(&model, &noisy, mode, &device);
        for t in 2..K {
            assert_eq!(
                a0[at(1, t)],
                a1[at(1, t)],
                "{mode:?}: padding leaked into action {t}"
            );
            assert_eq!(
                r0[at(1, t)],
                r1[at(1, t)],
                "{mode:?}: padding leaked into rtg {t}"
            );
        }
    }
}

#[test]
fn action_head_reads_r_t_and_rtg_head_reads_s_t() {
    let (model, device) = tiny();
    let raw = Raw::new();
    let t = 2;
    let base = run(&model, &raw, RtgMode::Visible, &device);

    // R_t: after s_t, before a_t. The action at t sees it; the RTG prediction at t does not.
    let mut r = raw.clone();
    r.rtg[at(0, t)] += 2.0;
    let with_r = run(&model, &r, RtgMode::Visible, &device);
    assert_ne!(
        base.0[at(0, t)],
        with_r.0[at(0, t)],
        "action head must see R_t"
    );
    assert_eq!(
        base.1[at(0, t)],
        with_r.1[at(0, t)],
        "RTG head must be read before R_t"
    );

    // a_t: the action head must be read before it (it predicts it).
    let mut a = raw.clone();
    a.actions[at(0, t) * A] += 2.0;
    let with_a = run(&model, &a, RtgMode::Visible, &device);
    assert_eq!(
        base.0[at(0, t)],
        with_a.0[at(0, t)],
        "action head must be read before a_t"
    );

    // s_t: both heads see it.
    let mut s = raw.clone();
    s.states[at(0, t) * S] += 2.0;
    let with_s = run(&model, &s, RtgMode::Visible, &device);
    assert_ne!(
        base.1[at(0, t)],
        with_s.1[at(0, t)],
        "RTG head must see s_t"
    );
    assert_ne!(
        base.0[at(0, t)],
        with_s.0[at(0, t)],
        "action head must see s_t"
    );
}

#[test]
fn return_first_reads_the_action_at_s_t_after_r_t_and_has_no_rtg_head() {
    let (model, device) = tiny_in(TokenOrder::ReturnFirst);
    assert_eq!(model.token_order(), TokenOrder::ReturnFirst);
    let raw = Raw::new();
    let t = 2;
    let base = run(&model, &raw, RtgMode::Visible, &device);
    assert!(base.1.is_empty(), "no RTG head in the return-first order");
    let changed = |edit: &dyn Fn(&mut Raw)| {
        let mut r = raw.clone();
        edit(&mut r);
        run(&model, &r, RtgMode::Visible, &device).0[at(0, t)] != base.0[at(0, t)]
    };
    assert!(changed(&|r| r.rtg[at(0, t)] += 2.0), "the action sees R_t");
    assert!(
        changed(&|r| r.states[at(0, t) * S] += 2.0),
        "the action sees s_t"
    );
    assert!(
        !changed(&|r| r.actions[at(0, t) * A] += 2.0),
        "read before a_t"
    );
    assert!(!changed(&|r| r.rtg[at(0, t + 1)] += 2.0), "blind to R_t+1");

    // Pre-training masks the RTG keys wherever they sit.
    let mut other = raw.clone();
    other.rtg.iter_mut().for_each(|r| *r = -*r * 50.0);
    assert_eq!(
        run(&model, &raw, RtgMode::Masked, &device),
        run(&model, &other, RtgMode::Masked, &device)
    );
}

#[test]
fn xavier_qkv_init_scales_only_the_attention_projections() {
    let _guard = RNG.lock().unwrap_or_else(|e| e.into_inner());
    let device = Device::flex();
    let std_of = |t: Tensor<2>| {
        let v: Vec<f32> = t.into_data().try_to_vec().unwrap();
        (v.iter().map(|x| x * x).sum::<f32>() / v.len() as f32).sqrt()
    };
    let (d, n) = (32, 8);
    let stds = |init: crate::QkvInit| {
        device.seed(5);
        let m = PdtConfig::new(n, 2)
            .with_embed_dim(d)
            .with_n_layer(1)
            .with_max_ep_len(10)
            .with_qkv_init(init)
            .init(&device);
        let attn = &m.blocks[0].attn;
        (
            std_of(attn.c_attn.weight.val()),
            std_of(attn.c_proj.weight.val()),
        )
    };
    let (qkv, proj) = stds(crate::QkvInit::Gpt2);
    assert!(
        (qkv - 0.02).abs() < 0.003 && (proj - 0.02).abs() < 0.003,
        "{qkv} {proj}"
    );
    // Glorot: uniform of bound sqrt(6 / (d + 3d)), std sqrt(2 / (d + 3d)).
    let (qkv, proj) = stds(crate::QkvInit::Xavier);
    let want = (2.0 / (4 * d) as f32).sqrt();
    assert!((qkv - want).abs() < 0.1 * want, "{qkv} vs {want}");
    assert!((proj - 0.02).abs() < 0.003, "{proj}");
}

#[test]
fn default_config_has_the_decision_transformer_size() {
    let device = Device::flex();
    let model = {
        let _guard = RNG.lock().unwrap_or_else(|e| e.into_inner());
        PdtConfig::new(11, 3).init(&device)
    };
    let (d, l) = (128, 3);
    let block =
        2 * (2 * d) + (d * 3 * d + 3 * d) + (d * d + d) + (d * 4 * d + 4 * d) + (4 * d * d + d);
    let embeds = 1000 * d + (11 * d + d) + (d + d) + (3 * d + d) + 2 * d;
    let heads = 2 * d + (d * 3 + 3) + (d * 64 + 64);
    assert_eq!(model.num_params(), l * block + embeds + heads);
}

#[test]
fn the_same_seed_gives_the_same_weights() {
    let _guard = RNG.lock().unwrap_or_else(|e| e.into_inner());
    let device = Device::flex();
    let cfg = PdtConfig::new(4, 2)
        .with_embed_dim(8)
        .with_n_layer(1)
        .with_max_ep_len(10);
    let weights = |seed| {
        device.seed(seed);
        let m = cfg.init(&device);
        m.embed_state
            .weight
            .val()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap()
    };
    assert_eq!(weights(3), weights(3));
    assert_ne!(weights(3), weights(4));
}

#[test]
fn the_mask_blocks_future_padded_and_pretraining_rtg_keys() {
    let device = Device::flex();
    let real =
        Tensor::<2, Bool>::from_data(TensorData::new(vec![false, true, true], [1, 3]), &device);
    let orders = [TokenOrder::StateFirst, TokenOrder::ReturnFirst];
    for (mode, order) in [RtgMode::Masked, RtgMode::Visible]
        .into_iter()
        .flat_map(|m| orders.map(|o| (m, o)))
    {
        let m: Vec<bool> = crate::attention_mask(real.clone(), mode, order, 2)
            .into_data()
            .try_to_vec()
            .unwrap();
        assert_eq!(m.len(), 2 * 9 * 9);
        for h in 0..2 {
            for i in 0..9 {
                for j in 0..9 {
                    let rtg_key = j % 3 == order.rtg_slot();
                    let want = j > i || j < 3 || (mode == RtgMode::Masked && rtg_key);
                    assert_eq!(
                        m[h * 81 + i * 9 + j],
                        want,
                        "{mode:?} {order:?} head {h} query {i} key {j}"
                    );
                }
            }
        }
    }
}

#[test]
fn dropout_masks_depend_on_the_key_only() {
    use super::{DropoutKey, dropout};
    let device = Device::flex();
    let x = Tensor::<2>::ones([64, 500], &device);
    let bits = |t: Tensor<2>| t.into_data().try_to_vec::<f32>().unwrap();
    let key = Some(DropoutKey(7));
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let two = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    let a = one.install(|| bits(dropout(x.clone(), 0.1, key)));
    let b = two.install(|| bits(dropout(x.clone(), 0.1, key)));
    assert_eq!(a, b, "thread count changed the mask");
    assert_ne!(a, bits(dropout(x.clone(), 0.1, Some(DropoutKey(8)))));
    assert_eq!(bits(dropout(x.clone(), 0.1, None)), vec![1.0; 32_000]);
    let dropped = a.iter().filter(|&&v| v == 0.0).count() as f64 / a.len() as f64;
    assert!((dropped - 0.1).abs() < 0.01, "dropped {dropped}");
    assert!(a.iter().all(|&v| v == 0.0 || (v - 1.0 / 0.9).abs() < 1e-6));
    // Different call sites of one step get different masks.
    assert_ne!(DropoutKey(7).at(0), DropoutKey(7).at(1));
}

#[test]
fn biases_start_at_zero_and_every_parameter_has_its_own_id() {
    use burn::module::{ModuleVisitor, Param};
    #[derive(Default)]
    struct Collect {
        ids: Vec<burn::module::ParamId>,
        sums: Vec<(usize, f32)>,
    }
    impl ModuleVisitor for Collect {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            self.ids.push(p.id);
            let v: Vec<f32> = p.val().into_data().try_to_vec().unwrap();
            self.sums.push((D, v.iter().map(|x| x.abs()).sum()));
        }
    }
    let (model, _) = tiny();
    let mut c = Collect::default();
    model.visit(&mut c);
    let mut ids = c.ids.clone();
    ids.sort_by_key(|id| id.val());
    ids.dedup();
    assert_eq!(ids.len(), c.ids.len(), "parameter ids collide");
    let bias: Vec<f32> = model.blocks[0]
        .attn
        .c_attn
        .bias
        .as_ref()
        .unwrap()
        .val()
        .into_data()
        .try_to_vec()
        .unwrap();
    assert!(
        bias.iter().all(|&b| b == 0.0),
        "Linear biases start at zero"
    );
    let head: Vec<f32> = model
        .predict_rtg
        .bias
        .as_ref()
        .unwrap()
        .val()
        .into_data()
        .try_to_vec()
        .unwrap();
    assert!(head.iter().all(|&b| b == 0.0));
    // Every 2-D weight is random, not zero.
    assert!(
        c.sums
            .iter()
            .filter(|(d, _)| *d == 2)
            .all(|&(_, s)| s > 0.0)
    );
}

/// `model` with a small wave added to every parameter: the initialisation's zero biases and
/// unit LayerNorms would hide a bias or scale a computation drops.
fn every_parameter_moved(model: Pdt) -> Pdt {
    use burn::module::{Module, ModuleMapper, Param};
    struct Wave(usize);
    impl ModuleMapper for Wave {
        fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let (id, value, mapper) = p.consume();
            let (shape, device) = (value.shape(), value.device());
            let n = shape.num_elements();
            self.0 += 1;
            let wave: Vec<f32> = (0..n)
                .map(|i| 0.2 * ((i * 7 + self.0 * 13) as f32 * 0.37).sin())
                .collect();
            let wave = Tensor::<1>::from_data(TensorData::new(wave, [n]), &device).reshape(shape);
            Param::from_mapped_value(id, value + wave, mapper)
        }
    }
    model.map(&mut Wave(0))
}

/// The rollout's forward on plain buffers ([`crate::fused::step`]) equals the training forward
/// at the newest step of every window an episode passes through, filling and then sliding, in
/// both token orders and both views of returns, for two episodes batched together, with one
/// layer (whose keys and values come with the tokens), two and three (the last layer attending
/// to its inputs, and a middle one).
#[test]
fn the_step_model_equals_the_full_forward_along_an_episode() {
    use crate::fused::step::{Head, Scratch, Slot, Window};
    let close = |a: &[f32], b: &[f32], what: &str| {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < 1e-5, "{what}: {x} vs {y}");
        }
    };
    let steps = 2 * K + 2;
    let wave = |i: usize, k: f32| ((i as f32 + k) * 0.7).sin();
    let state = |e: usize, t: usize| {
        (0..S)
            .map(|j| wave(t * S + j, e as f32))
            .collect::<Vec<_>>()
    };
    let action = |e: usize, t: usize| {
        (0..A)
            .map(|j| wave(t * A + j, 3.0 + e as f32))
            .collect::<Vec<_>>()
    };
    let rtg = |e: usize, t: usize| wave(t, 5.0 + e as f32) * 3.0;
    let configs = [1, 2, 3].into_iter().flat_map(|n_layer| {
        [TokenOrder::StateFirst, TokenOrder::ReturnFirst].map(|order| (order, n_layer))
    });
    for (order, n_layer) in configs {
        let (model, device) = tiny_deep(order, n_layer);
        let model = every_parameter_moved(model);
        for mode in [RtgMode::Masked, RtgMode::Visible] {
            let step = model.step_model(mode).unwrap();
            let mut windows = [Window::default(), Window::default()];
            let mut scratch = Scratch::default();
            for t in 0..steps {
                // The full forward over the window's k steps, the newest a_t a zero placeholder.
                let k = (t + 1).min(K);
                let from = t + 1 - k;
                let (mut st, mut ac, mut rt, mut ts) = (vec![], vec![], vec![], vec![]);
                for e in 0..B {
                    for u in from..=t {
                        st.extend(state(e, u));
                        ac.extend(if u < t { action(e, u) } else { vec![0.0; A] });
                        rt.push(rtg(e, u));
                        ts.push(u as i64);
                    }
                }
                let inputs = Inputs {
                    states: Tensor::from_data(TensorData::new(st, [B, k, S]), &device),
                    actions: Tensor::from_data(TensorData::new(ac, [B, k, A]), &device),
                    rtg: Tensor::from_data(TensorData::new(rt, [B, k, 1]), &device),
                    timesteps: Tensor::from_data(TensorData::new(ts, [B, k]), &device),
                    real: Tensor::from_data(TensorData::new(vec![true; B * k], [B, k]), &device),
                    dropout: None,
                };
                let full = model.forward(inputs, mode);
                let want: Vec<f32> = full.action.into_data().try_to_vec().unwrap();
                let want_action = |e: usize| &want[((e * k) + k - 1) * A..(e * k + k) * A];
                let what = format!("{order:?} {mode:?} {n_layer} layers, step {t}");
                match order {
                    TokenOrder::StateFirst => {
                        let logits: Vec<f32> =
                            full.rtg_logits.unwrap().into_data().try_to_vec().unwrap();
                        for (e, w) in windows.iter_mut().enumerate() {
                            step.push(w, Slot::State, &state(e, t), t);
                        }
                        let refs: Vec<&Window> = windows.iter().collect();
                        let got = step.read(&refs, &mut scratch, Head::Rtg);
                        for e in 0..B {
                            let want = &logits[(e * k + k - 1) * 7..(e * k + k) * 7];
                            close(
                                &got[e * 7..(e + 1) * 7],
                                want,
                                &format!("{what}: RTG logits"),
                            );
                        }
                        for (e, w) in windows.iter_mut().enumerate() {
                            step.push(w, Slot::Rtg, &[rtg(e, t)], t);
                        }
                        let refs: Vec<&Window> = windows.iter().collect();
                        let got = step.extend(&refs, &mut scratch);
                        for e in 0..B {
                            close(
                                &got[e * A..(e + 1) * A],
                                want_action(e),
                                &format!("{what}: action"),
                            );
                        }
                    }
                    TokenOrder::ReturnFirst => {
                        for (e, w) in windows.iter_mut().enumerate() {
                            step.push(w, Slot::Rtg, &[rtg(e, t)], t);
                            step.push(w, Slot::State, &state(e, t), t);
                        }
                        let refs: Vec<&Window> = windows.iter().collect();
                        let got = step.read(&refs, &mut scratch, Head::Action);
                        for e in 0..B {
                            close(
                                &got[e * A..(e + 1) * A],
                                want_action(e),
                                &format!("{what}: action"),
                            );
                        }
                    }
                }
                for (e, w) in windows.iter_mut().enumerate() {
                    step.push(w, Slot::Action, &action(e, t), t);
                }
            }
        }
    }
}
