//! The fast kernels against candle's own ops: outputs and the gradients of input, weight
//! and bias agree to 1e-4 (relative to the largest reference value) over a grid of shapes,
//! strides, paddings and output paddings.

use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::{Conv2dConfig, ConvTranspose2dConfig, VarBuilder, VarMap};
use gats_kernels::{Conv2d, ConvTranspose2d, GroupNorm};

/// The kernel switch is process-wide: one comparison at a time.
static SWITCH: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn rand(shape: &[usize], seed: u64) -> Tensor {
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.gen_range(-1.0..1.0)).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

/// Fills every parameter with values fixed by its name and `seed`.
fn randomise(vars: &VarMap, seed: u64) {
    let data = vars.data().lock().unwrap();
    for (name, v) in data.iter() {
        let salt: u64 = name.bytes().map(u64::from).sum();
        v.set(&rand(v.dims(), seed * 1000 + salt)).unwrap();
    }
}

fn assert_close(what: &str, got: &Tensor, want: &Tensor) {
    assert_eq!(got.dims(), want.dims(), "{what}: shapes differ");
    let scale = want
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
        .max(1e-6);
    let err = (got - want)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(
        err <= 1e-4 * scale,
        "{what}: max error {err} vs scale {scale}"
    );
}

/// Output and gradients (input, weight, bias) of `forward` under a random linear loss.
fn run(
    forward: impl Fn(&Tensor) -> Tensor,
    x: &Var,
    vars: &VarMap,
    seed: u64,
) -> Vec<(String, Tensor)> {
    let y = forward(x.as_tensor());
    let r = rand(y.dims(), seed);
    let grads = (y.clone() * r)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let mut out = vec![("output".to_string(), y)];
    out.push(("d input".to_string(), grads.get(x).unwrap().clone()));
    let data = vars.data().lock().unwrap();
    let mut names: Vec<_> = data.keys().cloned().collect();
    names.sort();
    for name in names {
        let g = grads.get(data[&name].as_tensor()).unwrap().clone();
        out.push((format!("d {name}"), g));
    }
    out
}

fn compare(label: &str, fast: Vec<(String, Tensor)>, slow: Vec<(String, Tensor)>) {
    assert_eq!(fast.len(), slow.len());
    for ((n, a), (_, b)) in fast.iter().zip(&slow) {
        assert_close(&format!("{label} {n}"), a, b);
    }
}

/// Builds the layer twice with the same parameters (from `seed`), runs it on `x0` with
/// the fast kernels and with candle's ops, and compares output and every gradient.
fn check_against_candle<M: Module>(
    label: &str,
    x0: &Tensor,
    seed: u64,
    r_seed: u64,
    build: impl Fn(VarBuilder) -> M,
) {
    let results: Vec<_> = [true, false]
        .iter()
        .map(|&fast| {
            let vars = VarMap::new();
            let layer = build(VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu));
            randomise(&vars, seed);
            let x = Var::from_tensor(x0).unwrap();
            let _guard = SWITCH.lock().unwrap_or_else(|e| e.into_inner());
            gats_kernels::set_enabled(fast);
            let out = run(|x| layer.forward(x).unwrap(), &x, &vars, r_seed);
            gats_kernels::set_enabled(true);
            out
        })
        .collect();
    let mut it = results.into_iter();
    compare(label, it.next().unwrap(), it.next().unwrap());
}

#[test]
fn conv2d_matches_candle() {
    let mut cases = 0;
    for (b, ci, co) in [(1, 1, 1), (3, 4, 5), (4, 2, 8)] {
        // Square: candle's own conv2d backward fails on some non-square inputs (its output
        // padding is taken from the height only); those are covered by the adjoint test below.
        for (h, w) in [(9, 9), (8, 8), (5, 5)] {
            for k in [1, 2, 3, 4, 8] {
                for stride in [1, 2, 3, 4] {
                    for padding in [0, 1, 2] {
                        if h + 2 * padding < k || w + 2 * padding < k {
                            continue;
                        }
                        let label = format!("b{b} {ci}→{co} {h}×{w} k{k} s{stride} p{padding}");
                        let cfg = Conv2dConfig {
                            padding,
                            stride,
                            ..Default::default()
                        };
                        let seed = cases as u64;
                        let x0 = rand(&[b, ci, h, w], seed + 1000);
                        check_against_candle(&label, &x0, seed, seed + 2000, |vb| {
                            Conv2d::new(ci, co, k, cfg, vb).unwrap()
                        });
                        cases += 1;
                    }
                }
            }
        }
    }
    assert!(cases > 300, "only {cases} cases ran");
}

/// [`Conv2d::forward_relu`] (conv and ReLU fused, one op) against candle's conv followed by
/// its ReLU: outputs and gradients, on both forward paths (space-to-depth taps, where the
/// batch covers the threads and the stride divides the kernel, and im2col).
#[test]
fn conv2d_relu_matches_conv_then_relu() {
    struct Fused(Conv2d);
    impl Module for Fused {
        fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
            self.0.forward_relu(x)
        }
    }
    let cases = [
        // (b, c_in, c_out, h, k, stride, padding)
        (4, 4, 8, 20, 8, 4, 0),
        (4, 32, 16, 10, 4, 2, 0),
        (3, 3, 5, 9, 3, 1, 1),
        (2, 16, 8, 9, 3, 1, 0),
        (1, 4, 6, 12, 4, 2, 1),
    ];
    for (i, (b, ci, co, h, k, stride, padding)) in cases.into_iter().enumerate() {
        let label = format!("relu b{b} {ci}→{co} {h}×{h} k{k} s{stride} p{padding}");
        let cfg = Conv2dConfig {
            padding,
            stride,
            ..Default::default()
        };
        let seed = 7000 + i as u64;
        let x0 = rand(&[b, ci, h, h], seed + 1000);
        check_against_candle(&label, &x0, seed, seed + 2000, |vb| {
            Fused(Conv2d::new(ci, co, k, cfg, vb).unwrap())
        });
    }
}

#[test]
fn conv_transpose2d_matches_candle() {
    let mut cases = 0;
    for (b, ci, co) in [(1, 1, 1), (3, 5, 4), (2, 8, 3)] {
        for (h, w) in [(5, 5), (3, 6), (1, 1)] {
            for k in [1, 2, 3, 4] {
                for stride in [1, 2, 3] {
                    for padding in [0, 1, 2] {
                        for output_padding in 0..stride {
                            let oh = ((h - 1) * stride + k + output_padding) as isize
                                - 2 * padding as isize;
                            let ow = ((w - 1) * stride + k + output_padding) as isize
                                - 2 * padding as isize;
                            if oh <= 0 || ow <= 0 {
                                continue;
                            }
                            let label = format!("b{b} {ci}→{co} {h}×{w} k{k} s{stride} p{padding} op{output_padding}");
                            let cfg = ConvTranspose2dConfig {
                                padding,
                                output_padding,
                                stride,
                                dilation: 1,
                            };
                            let seed = cases as u64;
                            let x0 = rand(&[b, ci, h, w], seed + 1000);
                            check_against_candle(&label, &x0, seed, seed + 2000, |vb| {
                                ConvTranspose2d::new(ci, co, k, cfg, vb).unwrap()
                            });
                            cases += 1;
                        }
                    }
                }
            }
        }
    }
    assert!(cases > 300, "only {cases} cases ran");
}

/// conv is linear in the input and in the weight, so for `y = conv(x, w)` and any `r`:
/// `Σ y·r = Σ x·dx = Σ w·dw` — an exact check of both gradients on any shape.
#[test]
fn gradients_are_adjoint_on_non_square_inputs() {
    let _guard = SWITCH.lock().unwrap_or_else(|e| e.into_inner());
    gats_kernels::set_enabled(true);
    let dot = |a: &Tensor, b: &Tensor| {
        (a * b)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    let mut cases = 0;
    for (h, w) in [(10, 7), (5, 6), (7, 12)] {
        for (k, stride, padding) in [(3, 2, 0), (4, 2, 1), (3, 1, 1), (2, 3, 2)] {
            let x = Var::from_tensor(&rand(&[2, 3, h, w], 1)).unwrap();
            let wt = Var::from_tensor(&rand(&[4, 3, k, k], 2)).unwrap();
            let y =
                gats_kernels::conv2d(x.as_tensor(), wt.as_tensor(), None, padding, stride).unwrap();
            let want = x.conv2d(&wt, padding, stride, 1, 1).unwrap();
            assert_close("non-square conv2d output", &y, &want);
            let r = rand(y.dims(), 3);
            let grads = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let (dx, dw) = (grads.get(&x).unwrap(), grads.get(&wt).unwrap());
            let yr = dot(&y, &r);
            for (what, v) in [("input", dot(&x, dx)), ("weight", dot(&wt, dw))] {
                assert!(
                    (v - yr).abs() <= 1e-4 * yr.abs().max(1.0),
                    "{h}×{w} k{k} s{stride} p{padding}: <{what}, d{what}> = {v}, <y, r> = {yr}"
                );
            }
            // And the transposed conv of the same geometry, back to the input's shape.
            let op = (h + 2 * padding - k) % stride;
            let z = gats_kernels::conv_transpose2d(&y, wt.as_tensor(), None, padding, op, stride)
                .unwrap();
            assert_eq!(z.dims()[2], h, "conv_transpose2d restores the height");
            cases += 1;
        }
    }
    assert_eq!(cases, 12);
}

#[test]
fn mismatched_shapes_are_errors_not_panics() {
    let _guard = SWITCH.lock().unwrap_or_else(|e| e.into_inner());
    gats_kernels::set_enabled(true);
    let x = rand(&[1, 3, 8, 8], 1);
    assert!(gats_kernels::conv2d(&x, &rand(&[4, 2, 3, 3], 2), None, 0, 1).is_err());
    assert!(gats_kernels::conv2d(&x, &rand(&[4, 3, 11, 11], 2), None, 1, 1).is_err());
    assert!(gats_kernels::conv_transpose2d(&x, &rand(&[3, 4, 3, 3], 2), None, 0, 2, 2).is_err());
    assert!(gats_kernels::conv_transpose2d(&x, &rand(&[3, 4, 1, 1], 2), None, 5, 0, 1).is_err());
    let w = rand(&[4, 3, 3, 3], 2);
    assert!(gats_kernels::conv2d(&x, &w, Some(&rand(&[5], 3)), 0, 1).is_err());
}

#[test]
fn group_norm_matches_candle() {
    let mut cases = 0;
    for (b, c, groups, h, w) in [
        (1, 8, 8, 5, 5),
        (3, 24, 8, 10, 10),
        (2, 6, 2, 3, 7),
        (4, 4, 1, 1, 1),
    ] {
        let seed = cases as u64;
        // Offset and scaled so the normalisation has something to do.
        let x0 = ((rand(&[b, c, h, w], seed + 7) * 3.0).unwrap() + 0.5).unwrap();
        check_against_candle(
            &format!("group norm b{b} c{c} g{groups} {h}×{w}"),
            &x0,
            seed,
            seed + 9,
            |vb| GroupNorm::new(groups, c, 1e-5, vb).unwrap(),
        );
        cases += 1;
    }
    assert_eq!(cases, 4);
}

#[test]
fn leaky_relu_matches_candle() {
    let x0 = rand(&[3, 5, 7, 9], 21);
    check_against_candle("leaky relu", &x0, 0, 22, |_| {
        candle_nn::func(|x| gats_kernels::leaky_relu(x, 0.2))
    });
    // ReLU is the slope-0 case; candle's own relu is the reference.
    let x = Var::from_tensor(&x0).unwrap();
    let vars = VarMap::new();
    let fast = run(|x| gats_kernels::relu(x).unwrap(), &x, &vars, 23);
    let slow = run(|x| x.relu().unwrap(), &x, &vars, 23);
    compare("relu", fast, slow);
}

#[test]
fn linear_matches_candle() {
    let mut cases = 0;
    // Small products run on one thread, large ones split over output columns / rows
    // (including splits that leave a thread one column, and the DQN's own layer).
    for (b, i, o) in [
        (1, 1, 1),
        (3, 7, 5),
        (1, 300, 64),
        (36, 300, 3),
        (5, 513, 2),
        (32, 3136, 512),
        (3, 6278, 512), // the RP's dense layer at a tree level's 3 children
    ] {
        let seed = cases as u64;
        let x0 = rand(&[b, i], seed + 30);
        check_against_candle(
            &format!("linear b{b} {i}→{o}"),
            &x0,
            seed,
            seed + 31,
            |vb| gats_kernels::Linear::new(i, o, vb).unwrap(),
        );
        cases += 1;
    }
    assert_eq!(cases, 7);
    let _guard = SWITCH.lock().unwrap_or_else(|e| e.into_inner());
    gats_kernels::set_enabled(true);
    let x = rand(&[2, 4], 1);
    assert!(gats_kernels::linear(&x, &rand(&[3, 5], 2), None).is_err());
    assert!(gats_kernels::linear(&x, &rand(&[3, 4], 2), Some(&rand(&[4], 3))).is_err());
}

#[test]
fn spectral_divide_matches_candle() {
    // A dense weight and a conv weight (rows = output channels, the rest flattened).
    for (i, shape) in [vec![7usize, 13], vec![6, 3, 4, 4]].into_iter().enumerate() {
        let seed = 40 + 10 * i as u64;
        let rows = shape[0];
        let cols: usize = shape[1..].iter().product();
        let w0 = rand(&shape, seed);
        let (u, v) = (rand(&[rows], seed + 1), rand(&[cols], seed + 2));
        let x = Var::from_tensor(&w0).unwrap();
        let vars = VarMap::new();
        let _guard = SWITCH.lock().unwrap_or_else(|e| e.into_inner());
        let mut sides = [true, false].map(|fast| {
            gats_kernels::set_enabled(fast);
            let f = |x: &Tensor| gats_kernels::spectral_divide(x, &u, &v).unwrap();
            run(f, &x, &vars, seed + 3)
        });
        gats_kernels::set_enabled(true);
        let slow = std::mem::take(&mut sides[1]);
        let fast = std::mem::take(&mut sides[0]);
        compare(&format!("spectral divide {shape:?}"), fast, slow);
    }
    let w = rand(&[3, 4], 1);
    assert!(gats_kernels::spectral_divide(&w, &rand(&[4], 2), &rand(&[4], 3)).is_err());
}
