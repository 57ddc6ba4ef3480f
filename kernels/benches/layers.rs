//! Per-layer times of the fast kernels: each conv of the DQN torso and a 1024³ GEMM as a
//! ceiling, forward and forward + backward, medians in ms with the GFLOP/s they reach.
//!
//! ```text
//! cargo bench -p gats-kernels --bench layers -- [--batch 36] [--reps 30] [--only dqn]
//! ```
//! Rows `UNET` time each level of the GDM's U-Net (ngf 24) forward in f32 and, where the CPU
//! has AVX-512 VNNI, with int8 products (`gats_kernels::Precision::Int8`), the two taking
//! turns rep by rep so that both see the same load (`--only unet`, and `--batch 1` for
//! planning's shapes).
//! Compare a layer with its row in `bench/nets` (whole nets, beside PyTorch).

use candle_core::{Device, Tensor, Var};
use std::time::Instant;

fn arg<T: std::str::FromStr>(name: &str, default: T) -> T {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn median(mut t: Vec<f64>) -> f64 {
    t.sort_by(|a, b| a.total_cmp(b));
    t.get(t.len() / 2).copied().unwrap_or(f64::NAN)
}

fn median_ms(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    median(
        (0..reps)
            .map(|_| {
                let s = Instant::now();
                f();
                s.elapsed().as_secs_f64() * 1e3
            })
            .collect(),
    )
}

/// `UNET` rows: each level of the GDM's U-Net at ngf 24 forward, f32 beside int8.
fn unet_levels(b: usize, reps: usize, only: &str, dev: &Device) -> candle_core::Result<()> {
    use gats_kernels::{set_precision, Precision};
    let int8 = gats_kernels::vnni::available();
    // (name, c_in, c_out, kernel, stride, padding, input side, transposed)
    let levels = [
        ("unet_e0", 5, 24, 4, 2, 1, 84, false),
        ("unet_e1", 24, 48, 4, 2, 0, 42, false),
        ("unet_e2", 48, 96, 4, 2, 1, 20, false),
        ("unet_e3", 96, 192, 4, 2, 1, 10, false),
        ("unet_e4", 192, 192, 3, 1, 1, 5, false),
        ("unet_d5", 198, 192, 3, 1, 1, 5, true),
        ("unet_d4", 390, 192, 3, 1, 1, 5, true),
        ("unet_d3", 390, 96, 4, 2, 1, 5, true),
        ("unet_d2", 198, 48, 4, 2, 1, 10, true),
        ("unet_d1", 102, 24, 4, 2, 0, 20, true),
        ("unet_d0", 54, 1, 4, 2, 1, 42, true),
    ];
    let mut sums = [0.0f64; 3];
    for (name, ci, co, k, s, p, h, transposed) in levels {
        if !name.contains(only) {
            continue;
        }
        let x = Tensor::rand(-1f32, 1.0, (b, ci, h, h), dev)?.relu()?;
        let shape = if transposed {
            (ci, co, k, k)
        } else {
            (co, ci, k, k)
        };
        let w = Tensor::rand(-0.1f32, 0.1, shape, dev)?;
        let run = || {
            drop(if transposed {
                gats_kernels::conv_transpose2d(&x, &w, None, p, 0, s).unwrap()
            } else {
                gats_kernels::conv2d(&x, &w, None, p, s).unwrap()
            })
        };
        // f32; int8 packing the weights at the call (set_precision forgets kept
        // packings); int8 with the packing kept from a call before (a served model's case).
        let mut t: [Vec<f64>; 3] = Default::default();
        run();
        for _ in 0..reps {
            for (v, t) in t.iter_mut().enumerate() {
                if v > 0 && !int8 {
                    continue;
                }
                set_precision(if v > 0 {
                    Precision::Int8
                } else {
                    Precision::F32
                });
                if v == 2 {
                    run();
                }
                let st = Instant::now();
                run();
                t.push(st.elapsed().as_secs_f64() * 1e3);
            }
        }
        set_precision(Precision::F32);
        let [m32, m8, kept] = t.map(median);
        sums.iter_mut()
            .zip([m32, m8, kept])
            .for_each(|(s, m)| *s += m);
        println!(
            "UNET {name} f32 {m32:.3} ms int8 {m8:.3} ms kept {kept:.3} ms ratio {:.2} kept {:.2}",
            m32 / m8,
            m32 / kept
        );
    }
    let [s32, s8, kept] = sums;
    println!(
        "UNET sum f32 {s32:.3} ms int8 {s8:.3} ms kept {kept:.3} ms ratio {:.2} kept {:.2}",
        s32 / s8,
        s32 / kept
    );
    Ok(())
}

fn main() -> candle_core::Result<()> {
    let b = arg("--batch", 36usize);
    let reps = arg("--reps", 30usize).max(1);
    let only: String = arg("--only", String::new());
    let dev = Device::Cpu;
    println!(
        "# gats-kernels layers, batch {b}, {} threads, median of {reps}",
        rayon::current_num_threads()
    );
    // (name, c_in, c_out, k, stride, h)
    let layers = [
        ("dqn_c1", 4, 32, 8, 4, 84),
        ("dqn_c2", 32, 64, 4, 2, 20),
        ("dqn_c3", 64, 64, 3, 1, 9),
        ("unet_e1_w24", 4, 24, 4, 2, 84),
        ("unet_e4_w24", 96, 192, 4, 2, 10),
    ];
    for (name, ci, co, k, s, h) in layers {
        if !name.contains(&only) {
            continue;
        }
        let x = Var::from_tensor(&Tensor::rand(-1f32, 1.0, (b, ci, h, h), &dev)?)?;
        let w = Var::from_tensor(&Tensor::rand(-0.1f32, 0.1, (co, ci, k, k), &dev)?)?;
        let bias = Var::from_tensor(&Tensor::zeros(co, candle_core::DType::F32, &dev)?)?;
        let o = (h - k) / s + 1;
        let gflop = 2.0 * (b * co * o * o * ci * k * k) as f64 / 1e9;
        let fwd = median_ms(reps, || {
            drop(gats_kernels::conv2d(&x, &w, Some(&bias), 0, s).unwrap());
        });
        // Backward alone (forward subtracted), with the gradient of the input, of the
        // weight, or of both.
        let bwd = |xv: &Tensor, wv: &Tensor| {
            median_ms(reps, || {
                let y = gats_kernels::conv2d(xv, wv, Some(&bias), 0, s).unwrap();
                drop(y.sum_all().unwrap().backward().unwrap());
            }) - fwd
        };
        let (xc, wc) = (x.as_tensor().detach(), w.as_tensor().detach());
        let (dx, dw, both) = (bwd(&x, &wc), bwd(&xc, &w), bwd(&x, &w));
        let rate = |ms: f64| gflop / ms * 1e3;
        println!(
            "LAYER {name} fwd {fwd:.3} ms ({:.0} GFLOP/s) | bwd dx {dx:.3} ({:.0}) dW {dw:.3} ({:.0}) both {both:.3}",
            rate(fwd),
            rate(dx),
            rate(dw)
        );
    }
    unet_levels(b, reps, &only, &dev)?;
    // The DQN's dense layer, and the same product through candle's matmul.
    let x = Tensor::rand(0f32, 1.0, (b, 3136), &dev)?;
    let w = Tensor::rand(0f32, 1.0, (512, 3136), &dev)?;
    let gflop = 2.0 * (b * 3136 * 512) as f64 / 1e9;
    let fc = median_ms(reps, || drop(gats_kernels::linear(&x, &w, None).unwrap()));
    let stock = median_ms(reps, || drop(x.matmul(&w.t().unwrap()).unwrap()));
    println!(
        "LAYER dqn_fc {fc:.3} ms ({:.0} GFLOP/s), candle matmul {stock:.3} ms",
        gflop / fc * 1e3
    );
    let a = Tensor::rand(0f32, 1.0, (1024, 1024), &dev)?;
    let gemm = median_ms(reps, || drop(a.matmul(&a).unwrap()));
    println!(
        "LAYER gemm_1024 {gemm:.3} ms ({:.0} GFLOP/s)",
        2.0 * 1024f64.powi(3) / gemm / 1e6
    );
    Ok(())
}
