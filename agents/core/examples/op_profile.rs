//! Times the individual ops of the encoder's stem (forward and backward pieces).
//!
//! `cargo run --release -p agent-core --example op_profile`
use std::time::Instant;

use agent_core::candle_core::{Device, Result, Tensor, Var, D};
use agent_core::{agent_rng, rng};

fn time(name: &str, n: usize, mut f: impl FnMut() -> Result<Tensor>) -> Result<()> {
    f()?;
    let t = Instant::now();
    for _ in 0..n {
        f()?;
    }
    println!(
        "{name:<48} {:8.3} ms",
        1e3 * t.elapsed().as_secs_f64() / n as f64
    );
    Ok(())
}

fn main() -> Result<()> {
    let d = Device::Cpu;
    let mut r = agent_rng(1);
    let x = rng::normal_tensor(&mut r, (16384, 240), &d)?;
    let w = Var::from_tensor(&rng::normal_tensor(&mut r, (240, 32), &d)?)?;
    let b = Var::from_tensor(&rng::normal_tensor(&mut r, 32, &d)?)?;
    let g = rng::normal_tensor(&mut r, (16384, 32), &d)?;
    let n = 20;
    time("x·W (16384,240)x(240,32)", n, || x.matmul(w.as_tensor()))?;
    time("xᵀ·g via x.t() (240,16384)x(16384,32)", n, || {
        x.t()?.matmul(&g)
    })?;
    time("xᵀ contiguous then matmul", n, || {
        x.t()?.contiguous()?.matmul(&g)
    })?;
    time("(gᵀ·x)ᵀ: g.t() matmul x", n, || g.t()?.matmul(&x))?;
    time("broadcast_add bias (16384,32)", n, || {
        g.broadcast_add(b.as_tensor())
    })?;
    time("relu (16384,32)", n, || g.relu())?;
    time("sum_keepdim(0) (16384,32)", n, || g.sum_keepdim(0))?;
    time("sum over rows via ones·g", n, || {
        Tensor::ones((1, 16384), agent_core::candle_core::DType::F32, &d)?.matmul(&g)
    })?;
    time("ge(0) + to_dtype + mul (relu grad)", n, || {
        g.ge(0f32)?
            .to_dtype(agent_core::candle_core::DType::F32)?
            .mul(&g)
    })?;
    time("full stem fwd+bwd", n, || {
        let y = x
            .matmul(w.as_tensor())?
            .broadcast_add(b.as_tensor())?
            .relu()?;
        let l = y.sum_all()?;
        let gr = l.backward()?;
        Ok(gr.get(w.as_tensor()).unwrap().clone())
    })?;
    let h = rng::normal_tensor(&mut r, (4096, 128), &d)?;
    let w1 = rng::normal_tensor(&mut r, (128, 64), &d)?;
    let g1 = rng::normal_tensor(&mut r, (4096, 64), &d)?;
    time("merge1 fwd (4096,128)x(128,64)", n, || h.matmul(&w1))?;
    time("merge1 grad x: g·Wᵀ (4096,64)x(64,128)", n, || {
        g1.matmul(&w1.t()?)
    })?;
    time("merge1 grad W: hᵀ·g", n, || h.t()?.matmul(&g1))?;
    let _ = D::Minus1;
    Ok(())
}
