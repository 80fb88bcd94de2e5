use burn::module::Param;
use burn::nn::LinearConfig;

use super::kernels::{DropMask, FRAC_1_SQRT_2, erf, exp_nonpositive};
use super::*;

fn wave(n: usize, k: f32) -> Vec<f32> {
    (0..n)
        .map(|i| ((i as f32 + k) * 0.37).sin() * 2.0 + 0.3)
        .collect()
}

fn vec_of<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().expect("float32 data")
}

fn close(a: &[f32], b: &[f32], tol: f32, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= tol * (1.0 + y.abs()),
            "{what}[{i}]: {x} vs {y}"
        );
    }
}

#[test]
fn erf_and_exp_match_f64_references() {
    let mut worst = (0f64, 0f64);
    for i in -20_000..=20_000 {
        let x = i as f32 * 5e-4; // [-10, 10]
        let exact_exp = (-(x as f64).abs()).exp();
        let e = exp_nonpositive(-x.abs()) as f64;
        worst.0 = worst.0.max((e - exact_exp).abs() / exact_exp.max(1e-30));
        // erf from the f64 complementary series is overkill; its derivative is the exp.
        let erf_ref = erf_f64(x as f64 * std::f64::consts::FRAC_1_SQRT_2);
        worst.1 = worst.1.max((erf(x * FRAC_1_SQRT_2) as f64 - erf_ref).abs());
    }
    assert!(worst.0 < 1e-6, "exp relative error {}", worst.0);
    assert!(worst.1 < 1e-6, "erf absolute error {}", worst.1);
}

/// erf by its Taylor series (|x| < 3) or its asymptotic continued fraction, in f64.
fn erf_f64(x: f64) -> f64 {
    if x.abs() > 3.0 {
        // erfc(x) ~ e^-x^2 / (x sqrt(pi)) (1 - 1/(2x^2) + 3/(4x^4) ...): ample beyond 3.
        let z = x.abs();
        let t = 1.0 - 1.0 / (2.0 * z * z) + 3.0 / (4.0 * z.powi(4)) - 15.0 / (8.0 * z.powi(6));
        let erfc = (-z * z).exp() / (z * std::f64::consts::PI.sqrt()) * t;
        return x.signum() * (1.0 - erfc);
    }
    let (mut term, mut sum) = (x, x);
    for n in 1..200 {
        term *= -x * x / n as f64;
        sum += term / (2 * n + 1) as f64;
    }
    sum * 2.0 / std::f64::consts::PI.sqrt()
}

fn layer(d_in: usize, d_out: usize, device: &Device) -> Linear {
    // `init` draws from the process-global RNG, which a seeded test elsewhere holds.
    let mut lin = {
        let _guard = crate::model::tests::RNG
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        LinearConfig::new(d_in, d_out).init(device)
    };
    lin.weight = Param::from_tensor(Tensor::from_data(
        TensorData::new(wave(d_in * d_out, 1.0), [d_in, d_out]),
        device,
    ));
    lin.bias = Some(Param::from_tensor(Tensor::from_data(
        TensorData::new(wave(d_out, 4.0), [d_out]),
        device,
    )));
    lin
}

#[test]
fn fused_linear_and_gelu_match_burns_outputs_and_gradients() {
    let device = Device::flex().autodiff();
    // 600 rows: two blocks of the GELU epilogue (EPILOGUE_ROWS), the second one partial.
    let (b, t, d_in, d_out) = (2, 300, 6, 7);
    for gelu in [false, true] {
        let lin = layer(d_in, d_out, &device);
        let x = Tensor::<3>::from_data(
            TensorData::new(wave(b * t * d_in, 0.0), [b, t, d_in]),
            &device,
        )
        .require_grad();
        let w = Tensor::<3>::from_data(
            TensorData::new(wave(b * t * d_out, 9.0), [b, t, d_out]),
            &device,
        );

        let (fused, reference) = match gelu {
            true => (
                linear_gelu(&lin, x.clone()),
                Gelu::new().forward(lin.forward(x.clone())),
            ),
            false => (linear(&lin, x.clone()), lin.forward(x.clone())),
        };
        let what = if gelu { "linear+gelu" } else { "linear" };
        close(
            &vec_of(fused.clone()),
            &vec_of(reference.clone()),
            1e-5,
            what,
        );

        let gf = (fused * w.clone()).sum().backward();
        let gr = (reference * w).sum().backward();
        let grad = |t: Tensor<3>, g| vec_of(t.grad(g).expect("x has a gradient"));
        close(&grad(x.clone(), &gf), &grad(x.clone(), &gr), 1e-4, "dx");
        let weight = lin.weight.val();
        let dw = |g| vec_of(weight.grad(g).expect("w has a gradient"));
        close(&dw(&gf), &dw(&gr), 1e-4, "dw");
        let bias = lin.bias.as_ref().expect("bias").val();
        let db = |g| vec_of(bias.grad(g).expect("b has a gradient"));
        close(&db(&gf), &db(&gr), 1e-4, "db");
    }
}

#[test]
fn without_autodiff_and_on_strided_inputs_it_is_the_same_linear() {
    let device = Device::flex();
    let lin = layer(4, 3, &device);
    // A transposed view: the fused op reads it in its logical order.
    let x = Tensor::<2>::from_data(TensorData::new(wave(20, 2.0), [4, 5]), &device).transpose(); // (5, 4)
    close(
        &vec_of(linear(&lin, x.clone())),
        &vec_of(lin.forward(x.clone())),
        1e-6,
        "eval",
    );
    let g = Gelu::new().forward(lin.forward(x.clone()));
    close(&vec_of(linear_gelu(&lin, x)), &vec_of(g), 1e-5, "eval gelu");
}

#[test]
fn frozen_weights_get_no_gradient_and_inputs_still_do() {
    let device = Device::flex().autodiff();
    let lin = layer(3, 2, &device).no_grad();
    let x = Tensor::<2>::from_data(TensorData::new(wave(6, 0.5), [2, 3]), &device).require_grad();
    let g = linear_gelu(&lin, x.clone()).sum().backward();
    assert!(lin.weight.val().grad(&g).is_none());
    let reference = Gelu::new().forward(lin.forward(x.clone())).sum().backward();
    close(
        &vec_of(x.grad(&g).expect("dx")),
        &vec_of(x.grad(&reference).expect("dx")),
        1e-4,
        "dx",
    );
}

#[test]
fn masked_softmax_matches_the_composed_softmax_and_its_gradient() {
    let device = Device::flex().autodiff();
    let (rows, tk) = (4, 7);
    // Row 0 sees one key, row 3 none (a padded query), the others a causal prefix.
    let blocked: Vec<bool> = (0..rows * tk)
        .map(|i| {
            let (r, c) = (i / tk, i % tk);
            r == 3 || c > r + 2 * (r > 0) as usize
        })
        .collect();
    let blocked = Tensor::<3, Bool>::from_data(TensorData::new(blocked, [1, rows, tk]), &device);
    let scores = Tensor::<3>::from_data(
        TensorData::new(wave(rows * tk, 3.0), [1, rows, tk]),
        &device,
    )
    .require_grad();
    let w = Tensor::<3>::from_data(
        TensorData::new(wave(rows * tk, 7.0), [1, rows, tk]),
        &device,
    );
    let scale = 0.7;

    let fused = masked_softmax(scores.clone(), blocked.clone(), scale);
    let reference = softmax(
        (scores.clone() * scale).mask_fill(blocked.clone(), MASKED),
        2,
    );
    let (f, r) = (vec_of(fused.clone()), vec_of(reference.clone()));
    close(&f[..3 * tk], &r[..3 * tk], 1e-6, "weights");
    assert!(
        f[3 * tk..].iter().all(|&v| v == 0.0),
        "a fully blocked row is zero"
    );
    let blocked_weights = f
        .iter()
        .zip(vec_of(blocked.clone().float()))
        .filter(|(_, b)| *b == 1.0);
    assert!(
        blocked_weights.into_iter().all(|(&v, _)| v == 0.0),
        "blocked keys get no weight"
    );

    let gf = vec_of(
        scores
            .grad(&(fused * w.clone()).sum().backward())
            .expect("grad"),
    );
    let gr = vec_of(
        scores
            .grad(&(reference * w).sum().backward())
            .expect("grad"),
    );
    close(&gf[..3 * tk], &gr[..3 * tk], 1e-5, "d scores");
    assert!(
        gf[3 * tk..].iter().all(|&v| v == 0.0),
        "nothing flows into a padded query"
    );
}

/// The composed form of [`causal_attention`]: split, scores, masked softmax, dropout, sum.
fn composed_attention(
    qkv: Tensor<3>,
    blocked: Tensor<4, Bool>,
    nh: usize,
    drop: Option<DropMask>,
) -> Tensor<3> {
    let [b, t, d3] = qkv.dims();
    let (d, hs) = (d3 / 3, d3 / 3 / nh);
    let qkv = qkv.reshape([b, t, 3, nh, hs]).permute([2, 0, 3, 1, 4]); // (3, B, nh, T, hs)
    let part = |i: usize| qkv.clone().slice(s![i..i + 1]).squeeze_dim::<4>(0); // (B, nh, T, hs)
    let scores = part(0).matmul(part(1).transpose()) * (1.0 / (hs as f64).sqrt()); // (B, nh, T, T)
    let mut w = softmax(scores.mask_fill(blocked, MASKED), 3); // (B, nh, T, T)
    if let Some(drop) = drop {
        let mask: Vec<f32> = (0..(b * nh * t * t) as u64).map(|i| drop.at(i)).collect();
        w = w * Tensor::<4>::from_data(TensorData::new(mask, [b, nh, t, t]), &part(0).device());
    }
    w.matmul(part(2)).swap_dims(1, 2).reshape([b, t, d]) // (B, T, d)
}

#[test]
fn fused_attention_matches_the_composed_form_and_its_gradient() {
    let device = Device::flex().autodiff();
    let (b, t) = (2, 5);
    for (nh, hs, p) in [(1, 4, 0.0), (2, 3, 0.0), (2, 3, 0.3)] {
        let d = nh * hs;
        // Causal, and context 1 cannot see key 1 (a blocked column, as the RTG mask's).
        let blocked: Vec<bool> = (0..b * nh * t * t)
            .map(|i| {
                let (bi, r, c) = (i / (nh * t * t), (i / t) % t, i % t);
                c > r || (bi == 1 && c == 1 && r > 1)
            })
            .collect();
        let blocked =
            Tensor::<4, Bool>::from_data(TensorData::new(blocked, [b, nh, t, t]), &device);
        let qkv = Tensor::<3>::from_data(
            TensorData::new(wave(b * t * 3 * d, 0.5), [b, t, 3 * d]),
            &device,
        )
        .require_grad();
        let w = Tensor::<3>::from_data(TensorData::new(wave(b * t * d, 2.0), [b, t, d]), &device);
        let key = (p > 0.0).then_some(DropoutKey(42));

        let fused = causal_attention(qkv.clone(), blocked.clone(), nh, p, key).expect("on the CPU");
        let drop = key.and_then(|DropoutKey(k)| DropMask::new(k, p));
        let reference = composed_attention(qkv.clone(), blocked, nh, drop);
        let what = format!("nh {nh}, p {p}");
        close(
            &vec_of(fused.clone()),
            &vec_of(reference.clone()),
            1e-5,
            &what,
        );

        let gf = vec_of(
            qkv.grad(&(fused * w.clone()).sum().backward())
                .expect("grad"),
        );
        let gr = vec_of(qkv.grad(&(reference * w).sum().backward()).expect("grad"));
        close(&gf, &gr, 1e-4, &format!("d qkv, {what}"));
    }
}

#[test]
fn dropout_changes_the_fused_attention_and_the_key_decides_how() {
    let device = Device::flex();
    let (b, t, d) = (1, 4, 2);
    let blocked = Tensor::<2, Bool>::tril_mask([t, t], 0, &device).reshape([b, 1, t, t]);
    let qkv = Tensor::<3>::from_data(
        TensorData::new(wave(b * t * 3 * d, 0.1), [b, t, 3 * d]),
        &device,
    );
    let run =
        |key| vec_of(causal_attention(qkv.clone(), blocked.clone(), 1, 0.5, key).expect("cpu"));
    assert_eq!(run(Some(DropoutKey(1))), run(Some(DropoutKey(1))));
    assert_ne!(run(Some(DropoutKey(1))), run(Some(DropoutKey(2))));
    assert_ne!(run(Some(DropoutKey(1))), run(None));
}

#[test]
fn fused_layer_norm_matches_burns_outputs_and_gradients() {
    let device = Device::flex().autodiff();
    let d = 20; // more than one 16-lane chunk
    let mut ln = burn::nn::LayerNormConfig::new(d).init(&device);
    ln.gamma = Param::from_tensor(Tensor::from_data(
        TensorData::new(wave(d, 1.0), [d]),
        &device,
    ));
    ln.beta = Some(Param::from_tensor(Tensor::from_data(
        TensorData::new(wave(d, 4.0), [d]),
        &device,
    )));
    let x = Tensor::<3>::from_data(TensorData::new(wave(2 * 4 * d, 0.0), [2, 4, d]), &device)
        .require_grad();
    let w = Tensor::<3>::from_data(TensorData::new(wave(2 * 4 * d, 9.0), [2, 4, d]), &device);

    let fused = layer_norm(&ln, x.clone()); // (2, 4, d)
    let reference = ln.forward(x.clone()); // (2, 4, d)
    close(
        &vec_of(fused.clone()),
        &vec_of(reference.clone()),
        1e-5,
        "y",
    );

    let gf = (fused * w.clone()).sum().backward();
    let gr = (reference * w).sum().backward();
    let grad = |g| vec_of(x.grad(g).expect("dx"));
    close(&grad(&gf), &grad(&gr), 1e-4, "dx");
    let gamma = ln.gamma.val();
    close(
        &vec_of(gamma.grad(&gf).expect("dg")),
        &vec_of(gamma.grad(&gr).expect("dg")),
        1e-4,
        "dgamma",
    );
    let beta = ln.beta.as_ref().expect("beta").val();
    close(
        &vec_of(beta.grad(&gf).expect("db")),
        &vec_of(beta.grad(&gr).expect("db")),
        1e-4,
        "dbeta",
    );
}

#[test]
fn linear_residual_matches_the_composed_form_and_its_gradients() {
    let device = Device::flex().autodiff();
    // 600 rows: the residual is added per block of the epilogue, the second one partial.
    let (b, t, d_in, d_out) = (2, 300, 5, 3);
    for key in [None, Some(DropoutKey(7))] {
        let lin = layer(d_in, d_out, &device);
        let h = Tensor::<3>::from_data(
            TensorData::new(wave(b * t * d_in, 0.0), [b, t, d_in]),
            &device,
        )
        .require_grad();
        let res = Tensor::<3>::from_data(
            TensorData::new(wave(b * t * d_out, 3.0), [b, t, d_out]),
            &device,
        )
        .require_grad();
        let w = Tensor::<3>::from_data(
            TensorData::new(wave(b * t * d_out, 9.0), [b, t, d_out]),
            &device,
        );
        let p = 0.25;

        let fused = linear_residual(&lin, h.clone(), res.clone(), p, key);
        let projected = lin.forward(h.clone());
        let reference = match key.and_then(|DropoutKey(k)| DropMask::new(k, p)) {
            Some(mask) => {
                let m = Tensor::<3>::from_data(
                    TensorData::new(mask.values(b * t * d_out), [b, t, d_out]),
                    &device,
                );
                res.clone() + projected * m
            }
            None => res.clone() + projected,
        };
        let what = format!("dropout {key:?}");
        close(
            &vec_of(fused.clone()),
            &vec_of(reference.clone()),
            1e-5,
            &what,
        );

        let gf = (fused * w.clone()).sum().backward();
        let gr = (reference * w).sum().backward();
        close(
            &vec_of(h.grad(&gf).expect("dh")),
            &vec_of(h.grad(&gr).expect("dh")),
            1e-4,
            "dh",
        );
        close(
            &vec_of(res.grad(&gf).expect("dres")),
            &vec_of(res.grad(&gr).expect("dres")),
            1e-6,
            "dres",
        );
        let weight = lin.weight.val();
        close(
            &vec_of(weight.grad(&gf).expect("dw")),
            &vec_of(weight.grad(&gr).expect("dw")),
            1e-4,
            "dw",
        );
        let bias = lin.bias.as_ref().expect("bias").val();
        close(
            &vec_of(bias.grad(&gf).expect("db")),
            &vec_of(bias.grad(&gr).expect("db")),
            1e-4,
            "db",
        );
    }
}
