//! Layers under int8 (`set_precision(Int8)`, process-wide, hence a test binary of its own):
//! a layer's weights are packed at its first call and kept, so later calls give the very
//! same outputs; the dense layer runs int8 at a tree level's few rows; both stay within
//! the quantisation error of f32; and changing the precision forgets every packing.

use candle_core::{Device, Module, Tensor};
use candle_nn::{Conv2dConfig, VarBuilder, VarMap};
use gats_kernels::{set_precision, vnni, Conv2d, Linear, Precision};

fn rand(shape: &[usize], lo: f32, hi: f32, seed: u64) -> Tensor {
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.gen_range(lo..hi)).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

/// Largest |got − want| over the largest |want|.
fn relative_error(got: &[f32], want: &[f32]) -> f32 {
    let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
    let err = got
        .iter()
        .zip(want)
        .fold(0f32, |m, (g, w)| m.max((g - w).abs()));
    err / scale
}

#[test]
fn int8_layers_keep_their_packing_and_stay_close_to_f32() {
    if !vnni::available() {
        eprintln!("this CPU has no AVX-512 VNNI: skipped");
        return;
    }
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, candle_core::DType::F32, &Device::Cpu);
    // The RP's first conv and its dense layer, at a depth-2 tree level's 9 rows and at 1.
    let conv = Conv2d::new(
        5,
        32,
        8,
        Conv2dConfig {
            stride: 4,
            ..Default::default()
        },
        vb.pp("conv"),
    )
    .unwrap();
    let dense = Linear::new(3136, 512, vb.pp("dense")).unwrap();
    for rows in [9, 1] {
        let img = rand(&[rows, 5, 84, 84], -1.0, 1.0, rows as u64);
        // After a ReLU, as the dense layers' inputs are.
        let x = rand(&[rows, 3136], -1.0, 1.0, 10 + rows as u64)
            .relu()
            .unwrap();
        set_precision(Precision::F32);
        let want = [conv.forward(&img).unwrap(), dense.forward(&x).unwrap()].map(|t| values(&t));
        assert!(set_precision(Precision::Int8));
        let first = [conv.forward(&img).unwrap(), dense.forward(&x).unwrap()].map(|t| values(&t));
        assert!(vnni::kept() >= 2, "both layers' weights are kept");
        let again = [conv.forward(&img).unwrap(), dense.forward(&x).unwrap()].map(|t| values(&t));
        for (layer, name) in ["conv", "dense"].iter().enumerate() {
            assert_eq!(
                again[layer], first[layer],
                "{name} at {rows} rows: the kept packing gives the first call's output"
            );
            let err = relative_error(&first[layer], &want[layer]);
            assert!(err < 0.02, "{name} at {rows} rows: off f32 by {err}");
            assert!(
                err > 1e-6,
                "{name} at {rows} rows: int8 gave f32's output ({err}): it did not run"
            );
        }
        set_precision(Precision::F32);
        assert_eq!(vnni::kept(), 0, "a precision change forgets every packing");
        let f32_again = values(&dense.forward(&x).unwrap());
        assert_eq!(f32_again, want[1], "f32 after int8 is f32 again");
    }
}
