//! Structured pruning of a trained GDM into a narrower one (a smaller `ngf`): the
//! channels each level keeps are the ones the net leans on most, so the narrow GDM starts
//! its fine-tuning close to what the wide one does instead of from scratch (a faster
//! generator for serving, issue 16; `gats-train prune`).
//!
//! A channel's weight is its scale (its GroupNorm's |γ| + |β|, or the norm of its filter
//! where the level has no norm) times the mass of the weights that read it downstream (the
//! next encoder level and the decoder's skip for an encoder channel, the next decoder
//! level for a decoder channel). Channels are chosen group by group so that each of the
//! narrow net's GroupNorm groups is drawn from one group of the wide net: where both have
//! as many groups, the best channels of each group; where the narrow net has fewer groups
//! of the same size, the best whole groups. The kept channels stay in their order.

use super::gdm::{groups, GdmConfig, ENC};
use candle_core::{DType, Device, Result, Tensor};
use std::collections::HashMap;

/// The tensors of a GDM of width `ngf` cut from `tensors`, a GDM of `from`'s sizes
/// (named as [`super::gdm::Gdm::new`] names them). `ngf` must not exceed `from.ngf`.
/// The result keeps the source's dtype.
pub fn prune_gdm(
    tensors: &HashMap<String, Tensor>,
    from: GdmConfig,
    ngf: usize,
) -> Result<HashMap<String, Tensor>> {
    if ngf == 0 || ngf > from.ngf {
        candle_core::bail!("a GDM of width {} cannot be cut to width {ngf}", from.ngf);
    }
    let dtype = tensors
        .get("e0.weight")
        .map(|t| t.dtype())
        .ok_or_else(|| candle_core::Error::Msg("not a GDM: no e0.weight".into()))?;
    let get = |name: &str| -> Result<Tensor> {
        tensors
            .get(name)
            .ok_or_else(|| candle_core::Error::Msg(format!("not a GDM: no {name}")))?
            .to_dtype(DType::F32)
    };
    let a = from.num_actions;
    let wide = |m: usize| from.ngf * m;
    // Decoder level l's input rows: the level below it (the bottleneck for l = 5), the
    // skip of encoder level l (none at l = 5), the action planes.
    let prev_rows = |l: usize| wide(ENC[l].0);
    let skip_rows = |l: usize| if l == 5 { 0 } else { wide(ENC[l].0) };

    // Per-channel mass of the weights that read a channel: the sum of |w| over every
    // other axis of `w`, taken along `axis` at `offset..offset + n`.
    let mass = |w: &Tensor, axis: usize, offset: usize, n: usize| -> Result<Vec<f32>> {
        let w = w.narrow(axis, offset, n)?.abs()?;
        let w = if axis == 0 {
            w
        } else {
            w.transpose(0, axis)?.contiguous()?
        };
        w.flatten_from(1)?.sum(1)?.to_vec1::<f32>()
    };
    let scale = |norm: &str, filters: &Tensor, out_axis: usize| -> Result<Vec<f32>> {
        match (
            tensors.get(&format!("{norm}.weight")),
            tensors.get(&format!("{norm}.bias")),
        ) {
            (Some(g), Some(b)) => {
                (g.to_dtype(DType::F32)?.abs()? + b.to_dtype(DType::F32)?.abs()?)?.to_vec1()
            }
            _ => {
                let w = if out_axis == 0 {
                    filters.clone()
                } else {
                    filters.transpose(0, out_axis)?.contiguous()?
                };
                w.sqr()?.flatten_from(1)?.sum(1)?.sqrt()?.to_vec1()
            }
        }
    };
    let times =
        |u: Vec<f32>, v: Vec<f32>| -> Vec<f32> { u.iter().zip(v).map(|(x, y)| x * y).collect() };
    let plus =
        |u: Vec<f32>, v: Vec<f32>| -> Vec<f32> { u.iter().zip(v).map(|(x, y)| x + y).collect() };

    // Encoder channels.
    let mut enc_keep = Vec::with_capacity(6);
    for (i, &(m, ..)) in ENC.iter().enumerate() {
        let w = get(&format!("e{i}.weight"))?;
        // Decoder level i reads it as its skip (as the level below it at the bottleneck).
        let at = if i == 5 { 0 } else { prev_rows(i) };
        let mut readers = mass(&get(&format!("d{i}.weight"))?, 0, at, wide(m))?;
        if i < 5 {
            readers = plus(
                readers,
                mass(&get(&format!("e{}.weight", i + 1))?, 1, 0, wide(m))?,
            );
        }
        let weight = times(scale(&format!("e{i}n"), &w, 0)?, readers);
        enc_keep.push(choose(&weight, ngf * m));
    }
    // Decoder channels: level l (1..=5) writes ENC[l - 1]'s width, read by level l - 1.
    let mut dec_keep: Vec<Vec<usize>> = vec![Vec::new(); 6];
    for l in 1..6 {
        let m = ENC[l - 1].0;
        let w = get(&format!("d{l}.weight"))?;
        let readers = mass(&get(&format!("d{}.weight", l - 1))?, 0, 0, wide(m))?;
        let weight = times(scale(&format!("d{l}n"), &w, 1)?, readers);
        dec_keep[l] = choose(&weight, ngf * m);
    }

    let dev = Device::Cpu;
    let pick = |t: &Tensor, axis: usize, idx: &[usize]| -> Result<Tensor> {
        let idx: Vec<u32> = idx.iter().map(|&i| i as u32).collect();
        t.index_select(&Tensor::new(idx.as_slice(), &dev)?, axis)
    };
    let mut out = HashMap::new();
    let mut put = |name: String, t: Tensor| -> Result<()> {
        out.insert(name, t.to_dtype(dtype)?);
        Ok(())
    };
    for i in 0..6 {
        let keep = &enc_keep[i];
        let w = pick(&get(&format!("e{i}.weight"))?, 0, keep)?;
        let w = if i == 0 {
            w
        } else {
            pick(&w, 1, &enc_keep[i - 1])?
        };
        put(format!("e{i}.weight"), w)?;
        put(
            format!("e{i}.bias"),
            pick(&get(&format!("e{i}.bias"))?, 0, keep)?,
        )?;
        if i > 0 {
            for p in ["weight", "bias"] {
                put(
                    format!("e{i}n.{p}"),
                    pick(&get(&format!("e{i}n.{p}"))?, 0, keep)?,
                )?;
            }
        }
    }
    for l in 0..6 {
        let below = if l == 5 {
            &enc_keep[5]
        } else {
            &dec_keep[l + 1]
        };
        let (p, s) = (prev_rows(l), skip_rows(l));
        let mut rows: Vec<usize> = below.clone();
        if l < 5 {
            rows.extend(enc_keep[l].iter().map(|c| p + c));
        }
        rows.extend((0..a).map(|k| p + s + k));
        let w = pick(&get(&format!("d{l}.weight"))?, 0, &rows)?;
        let (w, b) = if l == 0 {
            (w, get("d0.bias")?)
        } else {
            let keep = &dec_keep[l];
            for q in ["weight", "bias"] {
                put(
                    format!("d{l}n.{q}"),
                    pick(&get(&format!("d{l}n.{q}"))?, 0, keep)?,
                )?;
            }
            (
                pick(&w, 1, keep)?,
                pick(&get(&format!("d{l}.bias"))?, 0, keep)?,
            )
        };
        put(format!("d{l}.weight"), w)?;
        put(format!("d{l}.bias"), b)?;
    }
    Ok(out)
}

/// Which `n` of `weight.len()` channels to keep, group by group (module docs), in order.
fn choose(weight: &[f32], n: usize) -> Vec<usize> {
    let wide = weight.len();
    let (gw, gn) = (groups(wide), groups(n));
    let best = |cands: &mut Vec<usize>, k: usize| {
        cands.sort_by(|&x, &y| weight[y].total_cmp(&weight[x]).then(x.cmp(&y)));
        cands.truncate(k);
    };
    let mut keep = if gw == gn {
        let (sw, sn) = (wide / gw, n / gn);
        (0..gw)
            .flat_map(|g| {
                let mut c: Vec<usize> = (g * sw..(g + 1) * sw).collect();
                best(&mut c, sn);
                c
            })
            .collect()
    } else if wide / gw == n / gn {
        let size = wide / gw;
        let group_weight: Vec<f32> = (0..gw)
            .map(|g| weight[g * size..(g + 1) * size].iter().sum())
            .collect();
        let mut g: Vec<usize> = (0..gw).collect();
        g.sort_by(|&x, &y| group_weight[y].total_cmp(&group_weight[x]).then(x.cmp(&y)));
        g.truncate(gn);
        g.into_iter()
            .flat_map(|g| g * size..(g + 1) * size)
            .collect()
    } else {
        let mut c: Vec<usize> = (0..wide).collect();
        best(&mut c, n);
        c
    };
    keep.sort_unstable();
    keep
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nets::gdm::Gdm;
    use candle_nn::{VarBuilder, VarMap};

    use crate::nets::testing::residual_gdm_config as cfg;

    fn gdm_tensors(ngf: usize) -> Result<HashMap<String, Tensor>> {
        let vars = VarMap::new();
        Gdm::new(
            cfg(ngf),
            VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu),
        )?;
        Ok(crate::ckpt::tensors_of(&vars))
    }

    fn same(a: &HashMap<String, Tensor>, b: &HashMap<String, Tensor>) -> Result<()> {
        let mut names: Vec<_> = a.keys().collect();
        names.sort();
        let mut other: Vec<_> = b.keys().collect();
        other.sort();
        assert_eq!(names, other);
        for n in names {
            assert_eq!(a[n].dims(), b[n].dims(), "{n}");
            let gap = (&a[n] - &b[n])?
                .abs()?
                .flatten_all()?
                .max(0)?
                .to_scalar::<f32>()?;
            assert_eq!(gap, 0.0, "{n} differs");
        }
        Ok(())
    }

    /// Cutting a GDM to its own width changes nothing.
    #[test]
    fn pruning_to_the_same_width_is_the_identity() -> Result<()> {
        let t = gdm_tensors(8)?;
        same(&prune_gdm(&t, cfg(8), 8)?, &t)
    }

    /// A narrow GDM hidden inside a wide one (its channels interleaved with channels that
    /// nothing reads and that carry nothing) comes back out, weight for weight, and the
    /// cut loads into a net of the narrow width.
    #[test]
    fn pruning_finds_the_channels_the_net_uses() -> Result<()> {
        let (n, w) = (8, 16);
        // The decoder's weights made heavy, so that reading a channel's skip in the wrong
        // rows would weigh a dead channel over a live one.
        let mut narrow = gdm_tensors(n)?;
        for (k, t) in narrow.iter_mut() {
            if k.starts_with('d') && k.ends_with(".weight") && !k.contains('n') {
                *t = (&*t * 100.0)?;
            }
        }
        // Channel c of a narrow encoder level of width k sits at 2c + 1 of the wide level
        // (2k), of a decoder level at 2c: both have 8 GroupNorm groups, each wide group
        // half live, half dead. The dead channels are computed (their GroupNorm scales are
        // 1, as the live ones') but nothing reads them: only where the weights that read a
        // channel are looked for in the right rows are the live ones found.
        let enc = |k: usize| -> Vec<usize> { (0..k).map(|c| 2 * c + 1).collect() };
        let dec = |k: usize| -> Vec<usize> { (0..k).map(|c| 2 * c).collect() };
        let mut wide = HashMap::new();
        let embed = |t: &Tensor, axes: &[(usize, Vec<usize>, usize)]| -> Result<Tensor> {
            // Scatter `t` into zeros: along each (axis, positions, wide size).
            let mut x = t.clone();
            for (axis, pos, size) in axes {
                let mut dims = x.dims().to_vec();
                dims[*axis] = *size;
                let mut parts = Vec::with_capacity(*size);
                for i in 0..*size {
                    match pos.iter().position(|p| p == &i) {
                        Some(j) => parts.push(x.narrow(*axis, j, 1)?),
                        None => {
                            let mut d = dims.clone();
                            d[*axis] = 1;
                            parts.push(Tensor::zeros(d, DType::F32, &Device::Cpu)?);
                        }
                    }
                }
                x = Tensor::cat(&parts, *axis)?;
            }
            Ok(x)
        };
        let a = 6;
        for (i, &(m, ..)) in ENC.iter().enumerate() {
            let out = (0, enc(n * m), w * m);
            let w_axes = if i == 0 {
                vec![out.clone()]
            } else {
                vec![out.clone(), (1, enc(n * ENC[i - 1].0), w * ENC[i - 1].0)]
            };
            wide.insert(
                format!("e{i}.weight"),
                embed(&narrow[&format!("e{i}.weight")], &w_axes)?,
            );
            for p in ["e{i}.bias", "e{i}n.weight", "e{i}n.bias"] {
                let p = p.replace("{i}", &i.to_string());
                if let Some(t) = narrow.get(&p) {
                    wide.insert(p, embed(t, std::slice::from_ref(&out))?);
                }
            }
        }
        for l in 0..6 {
            let (pm, sm) = (ENC[l].0, if l == 5 { 0 } else { ENC[l].0 });
            let mut rows = if l == 5 { enc(n * pm) } else { dec(n * pm) };
            rows.extend(enc(n * sm).iter().map(|r| r + w * pm));
            rows.extend((0..a).map(|k| w * pm + w * sm + k));
            let rows = (0, rows, w * pm + w * sm + a);
            let cols = if l == 0 {
                None
            } else {
                Some((1, dec(n * ENC[l - 1].0), w * ENC[l - 1].0))
            };
            let mut axes = vec![rows];
            axes.extend(cols.clone());
            wide.insert(
                format!("d{l}.weight"),
                embed(&narrow[&format!("d{l}.weight")], &axes)?,
            );
            for p in ["d{l}.bias", "d{l}n.weight", "d{l}n.bias"] {
                let p = p.replace("{l}", &l.to_string());
                let Some(t) = narrow.get(&p) else { continue };
                wide.insert(
                    p,
                    match &cols {
                        Some((_, pos, size)) => embed(t, &[(0, pos.clone(), *size)])?,
                        None => t.clone(),
                    },
                );
            }
        }
        for (k, t) in wide.iter_mut() {
            if k.ends_with("n.weight") {
                *t = t.ones_like()?;
            }
        }
        // The wide tensors really are a wide GDM's.
        let shapes = gdm_tensors(w)?;
        for (k, t) in &shapes {
            assert_eq!(wide[k].dims(), t.dims(), "{k}");
        }
        let cut = prune_gdm(&wide, cfg(w), n)?;
        same(&cut, &narrow)?;
        let vars = VarMap::new();
        Gdm::new(
            cfg(n),
            VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu),
        )?;
        crate::ckpt::load_into(&vars, &cut, "gdm")
            .map_err(|e| candle_core::Error::Msg(e.to_string()))
    }

    #[test]
    fn widening_is_refused() -> Result<()> {
        assert!(prune_gdm(&gdm_tensors(8)?, cfg(8), 9).is_err());
        assert!(prune_gdm(&gdm_tensors(8)?, cfg(8), 0).is_err());
        Ok(())
    }

    #[test]
    fn whole_groups_are_kept_where_the_narrow_level_has_fewer() {
        // 24 channels in 8 groups of 3 cut to 12 in 4 groups of 3: groups 1, 4, 5, 7 weigh most.
        let mut w = vec![0.1f32; 24];
        for g in [1, 4, 5, 7] {
            for c in 0..3 {
                w[g * 3 + c] = 1.0;
            }
        }
        w[0] = 2.0; // one strong channel does not carry a weak group
        assert_eq!(
            choose(&w, 12),
            vec![3, 4, 5, 12, 13, 14, 15, 16, 17, 21, 22, 23]
        );
        // 48 in 8 groups of 6 cut to 24 in 8 groups of 3: the best three of each group.
        let w: Vec<f32> = (0..48).map(|c| ((c * 7) % 6) as f32).collect();
        let keep = choose(&w, 24);
        assert_eq!(keep.len(), 24);
        for g in 0..8 {
            let mine: Vec<usize> = keep.iter().copied().filter(|c| c / 6 == g).collect();
            assert_eq!(mine.len(), 3, "group {g}");
            assert!(mine.iter().all(|&c| w[c] >= 3.0), "group {g}: {mine:?}");
        }
    }
}
