//! The workspace builds against candle-core 0.11.1 with its backward pass patched
//! (`third_party/README.md`): first gradient contributions are stored instead of added to zeroes,
//! and constants get no gradient. These tests pin what the patch changes and what it must keep;
//! the first fails on upstream candle-core, which stores a gradient for the constant.

use candle_core::{DType, Device, Result, Tensor, Var};

/// Deterministic f64 values in [0.5, 1.5): no zeroes to divide by.
fn det(shape: &[usize], seed: u64) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    let mut s = seed.wrapping_mul(6_364_136_223_846_793_005) | 1;
    let v: Vec<f64> = (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            0.5 + (s >> 11) as f64 / (1u64 << 53) as f64
        })
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu)
}

fn bits(t: &Tensor) -> Result<Vec<u64>> {
    Ok(t.flatten_all()?
        .to_vec1::<f64>()?
        .into_iter()
        .map(f64::to_bits)
        .collect())
}

#[test]
fn a_constant_operand_gets_no_gradient_and_the_variable_its_own() -> Result<()> {
    let w = Var::from_tensor(&det(&[2, 3], 1)?)?;
    let c = det(&[2, 3], 2)?;
    let mask = det(&[3], 3)?;
    let table = det(&[3, 4], 4)?;
    // w·c, a broadcast mask, a product with a constant matrix and a division by a constant.
    let y = (w.as_tensor() * &c)?.broadcast_add(&mask)?;
    let loss = (y.matmul(&table)?.sum_all()? + (w.as_tensor() / &c)?.sum_all()?)?;
    let grads = loss.backward()?;
    for (name, t) in [("c", &c), ("mask", &mask), ("table", &table)] {
        assert!(grads.get(t).is_none(), "the constant {name} got a gradient");
    }
    // d/dw = c · (table · 1)ᵀ + 1 / c, in f64.
    let rows = table.sum(1)?; // [3]
    let want = (c.broadcast_mul(&rows)? + c.recip()?)?;
    let got = grads.get(w.as_tensor()).expect("w has a gradient");
    let (g, e) = (
        got.flatten_all()?.to_vec1::<f64>()?,
        want.flatten_all()?.to_vec1::<f64>()?,
    );
    for (a, b) in g.iter().zip(&e) {
        assert!((a - b).abs() <= 1e-12 * b.abs().max(1.0), "{a} vs {b}");
    }
    Ok(())
}

#[test]
fn a_strided_first_contribution_comes_back_contiguous() -> Result<()> {
    let x = Var::from_tensor(&det(&[3, 4], 5)?)?;
    let w = det(&[4, 3], 6)?;
    // Only path: a transpose, whose backward hands back a transposed view.
    let loss = (x.as_tensor().t()? * &w)?.sum_all()?;
    let grads = loss.backward()?;
    let g = grads.get(x.as_tensor()).expect("x has a gradient");
    assert!(g.is_contiguous());
    assert_eq!(bits(g)?, bits(&w.t()?.contiguous()?)?);
    // A broadcast view (a scalar's gradient spread over a shape) as well.
    let s = Var::from_tensor(&Tensor::new(&[0.5f64], &Device::Cpu)?)?;
    let loss = (s.as_tensor().broadcast_as((1, 4))? * det(&[1, 4], 7)?)?.sum_all()?;
    let gs = loss.backward()?;
    assert!(gs
        .get(s.as_tensor())
        .expect("s has a gradient")
        .is_contiguous());
    Ok(())
}

#[test]
fn every_use_of_a_tensor_is_summed_and_first_subtractions_negated() -> Result<()> {
    let x = Var::from_tensor(&det(&[5], 8)?)?;
    let c = det(&[5], 9)?;
    let xt = x.as_tensor();
    // (c − x) + x·x + (x + x) + cat(x, x): d/dx = −1 + 2x + 2 + 2.
    let cat = Tensor::cat(&[xt, xt], 0)?.sum_all()?;
    let loss = ((&c - xt)?.sum_all()? + (xt * xt)?.sum_all()? + (xt + xt)?.sum_all()? + cat)?;
    let grads = loss.backward()?;
    let want = ((xt * 2.0)? + 3.0)?.to_vec1::<f64>()?;
    let got = grads.get(xt).expect("x").to_vec1::<f64>()?;
    for (a, b) in got.iter().zip(&want) {
        // Seven contributions summed in the graph's order, not 2x + 3's.
        assert!((a - b).abs() <= 1e-14, "{a} vs {b}");
    }
    // Alone, the first subtraction stores −g: exactly −1.
    let loss = (&c - xt)?.sum_all()?;
    let g = loss.backward()?;
    let g = g.get(xt).expect("x").to_vec1::<f64>()?;
    assert!(g.iter().all(|v| v.to_bits() == (-1f64).to_bits()));
    Ok(())
}

#[test]
fn mismatched_first_contributions_are_refused_as_the_sum_refused_them() -> Result<()> {
    // Candle's own backward never produces one; the check is the one the addition made. Reach it
    // through a custom op whose backward returns the wrong dtype.
    struct WrongDtype;
    impl candle_core::CustomOp1 for WrongDtype {
        fn name(&self) -> &'static str {
            "wrong-dtype"
        }
        fn cpu_fwd(
            &self,
            s: &candle_core::CpuStorage,
            l: &candle_core::Layout,
        ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
            Ok((s.clone(), l.shape().clone()))
        }
        fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
            Ok(Some(grad.to_dtype(DType::F32)?))
        }
    }
    let x = Var::from_tensor(&det(&[4], 10)?)?;
    let loss = x.as_tensor().apply_op1(WrongDtype)?.sum_all()?;
    let err = loss
        .backward()
        .expect_err("a f32 gradient for a f64 tensor");
    assert!(err.to_string().contains("dtype"), "{err}");
    Ok(())
}
