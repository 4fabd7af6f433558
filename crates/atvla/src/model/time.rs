//! Sine–cosine time embedding of the flow-matching time (openpi `posemb_sincos` in
//! `src/openpi/models/pi0.py`; LeRobot `create_sinusoidal_pos_embedding`).

/// `fraction = linspace(0, 1, dim/2)`, `period = min·(max/min)^fraction`,
/// `[sin(2π t / period) | cos(2π t / period)]`, computed in f64 and rounded to f32 as LeRobot does.
pub fn posemb_sincos(t: f32, dim: usize, min_period: f64, max_period: f64) -> Vec<f32> {
    let half = dim / 2;
    let mut out = vec![0f32; dim];
    for i in 0..half {
        let frac = linspace_point(i, half);
        let period = min_period * (max_period / min_period).powf(frac);
        let scaling = 1.0 / period * 2.0 * std::f64::consts::PI;
        let arg = scaling * t as f64;
        out[i] = arg.sin() as f32;
        out[half + i] = arg.cos() as f32;
    }
    out
}

/// `torch.linspace(0, 1, n)[i]` in f64 (torch fills the second half from the end).
fn linspace_point(i: usize, n: usize) -> f64 {
    if n <= 1 {
        return 0.0;
    }
    let step = 1.0 / (n - 1) as f64;
    if i < n / 2 {
        step * i as f64
    } else {
        1.0 - step * (n - 1 - i) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints() {
        let e = posemb_sincos(0.0, 8, 4e-3, 4.0);
        assert_eq!(&e[..4], &[0.0; 4]);
        assert_eq!(&e[4..], &[1.0; 4]);
        // Last frequency has period max_period: sin(2π·t/4) at t = 1 is 1.
        let e = posemb_sincos(1.0, 8, 4e-3, 4.0);
        assert!((e[3] - 1.0).abs() < 1e-6);
    }
}
