//! Finite Scalar Quantization (Mentzer et al. 2023, "Finite Scalar Quantization: VQ-VAE
//! Made Simple", arXiv:2309.15505) as the PyPI package `vector-quantize-pytorch` computes
//! it (`vector_quantize_pytorch.FSQ`, which the tests use as the oracle).
//!
//! A latent of `d` dimensions with `c` channels each is a tensor `[..., d * c]`; channel
//! `i` has `L_i` levels. Per channel, with eps = 1e-3:
//! `half_l = (L - 1)(1 + eps) / 2`, `offset = 0.5` for even L else 0,
//! `shift = atanh(offset / half_l)`, `bound(v) = tanh(v + shift) * half_l - offset`,
//! `q = round_ste(bound(v))`, `code = q / floor(L / 2)`.
//!
//! On CPU in float32 the whole of it, forward and the straight-through backward, is one
//! kernel (`csrc/fsq.cpp`): composed from ATen ops it is seven passes whose per-channel
//! constants broadcast over a last dimension of c entries, which does not vectorise.
//! Everything else (CUDA, other kinds, and code outside a [`crate::fused::scope`] that
//! turns the kernels on: `system.fused_kernels`) takes [`Fsq::quantize_composed`], the
//! reference the tests compare the kernel with.

use std::ffi::{c_char, CStr};

use tch::{Device, Kind, Tensor};

unsafe extern "C" {
    fn iqrl_fsq(
        x: *const torch_sys::C_tensor,
        shift: *const torch_sys::C_tensor,
        half_l: *const torch_sys::C_tensor,
        offset: *const torch_sys::C_tensor,
        half_width: *const torch_sys::C_tensor,
        err: *mut c_char,
        err_len: usize,
    ) -> *mut torch_sys::C_tensor;
}

/// The eps of the bound (the reference library's default).
const EPS: f64 = 1e-3;

/// FSQ with a fixed levels list; holds no trainable parameters.
#[derive(Debug)]
pub struct Fsq {
    levels: Vec<i64>,
    /// `half_l` per channel, `[c]`.
    half_l: Tensor,
    /// `offset` per channel, `[c]`.
    offset: Tensor,
    /// `shift` per channel, `[c]`.
    shift: Tensor,
    /// `floor(L / 2)` per channel, `[c]`.
    half_width: Tensor,
    /// Mixed-radix basis `[1, L_1, L_1 L_2, ...]`, `[c]`, i64.
    basis: Tensor,
}

impl Clone for Fsq {
    fn clone(&self) -> Self {
        Self::new(&self.levels, self.half_l.device())
    }
}

impl Fsq {
    /// FSQ for `levels` (each at least 2), constants on `device`.
    pub fn new(levels: &[i64], device: tch::Device) -> Self {
        // The constants are computed with libtorch's f32 arithmetic in the reference's
        // order of operations (int32 levels tensor, Python-float eps), so that they are
        // bit-identical to the oracle's buffers and rounding ties fall the same way.
        let l = Tensor::from_slice(&levels.iter().map(|&l| l as i32).collect::<Vec<i32>>());
        let half_l = (&l - 1) * (1.0 + EPS) / 2.0;
        let even = l.remainder(2).eq(0);
        let offset = even.to_kind(Kind::Float) * 0.5;
        let shift = (&offset / &half_l).atanh();
        let half_width = l.floor_divide_scalar(2).to_kind(Kind::Float);
        let mut basis = Vec::with_capacity(levels.len());
        let mut acc = 1i64;
        for &lv in levels {
            basis.push(acc);
            acc *= lv;
        }
        let d = |t: Tensor| t.to_kind(Kind::Float).to_device(device);
        Self {
            levels: levels.to_vec(),
            half_l: d(half_l),
            offset: d(offset),
            shift: d(shift),
            half_width: d(half_width),
            basis: Tensor::from_slice(&basis).to_device(device),
        }
    }

    /// The levels list.
    pub fn levels(&self) -> &[i64] {
        &self.levels
    }

    /// Channels per latent dimension, `c`.
    pub fn channels(&self) -> i64 {
        self.levels.len() as i64
    }

    /// Codebook size per latent dimension, `prod L_i`.
    pub fn codebook_size(&self) -> i64 {
        self.levels.iter().product()
    }

    /// Quantises `x: [..., d * c]` to normalised codes `[..., d * c]`, with
    /// straight-through gradients (the gradient of the bound passes the rounding).
    pub fn quantize(&self, x: &Tensor) -> Tensor {
        let shape = x.size();
        let c = self.channels();
        let last = *shape.last().expect("FSQ input has at least one dimension");
        assert!(last % c == 0, "FSQ input's last dimension {last} is not a multiple of {c}");
        if !crate::fused::enabled()
            || x.device() != Device::Cpu
            || x.kind() != Kind::Float
            || self.half_l.device() != Device::Cpu
        {
            return self.quantize_composed(x);
        }
        let mut err = [0 as c_char; 512];
        let consts = [&self.shift, &self.half_l, &self.offset, &self.half_width];
        // SAFETY: the five pointers are live tensors borrowed for the call; the kernel
        // returns a new heap tensor that `from_ptr` takes ownership of, or null with a
        // NUL-terminated message in `err`.
        unsafe {
            let [shift, half_l, offset, half_width] = consts.map(|t| t.as_ptr());
            let out = iqrl_fsq(
                x.as_ptr(),
                shift,
                half_l,
                offset,
                half_width,
                err.as_mut_ptr(),
                err.len(),
            );
            if out.is_null() {
                let why = CStr::from_ptr(err.as_ptr()).to_string_lossy();
                panic!("FSQ on x {shape:?}: {why}");
            }
            Tensor::from_ptr(out)
        }
    }

    /// [`Fsq::quantize`] from ATen ops (CUDA, kinds other than float32; the reference).
    pub fn quantize_composed(&self, x: &Tensor) -> Tensor {
        let shape = x.size();
        let c = self.channels();
        let last = *shape.last().expect("FSQ input has at least one dimension");
        assert!(last % c == 0, "FSQ input's last dimension {last} is not a multiple of {c}");
        let mut grouped = shape.clone();
        *grouped.last_mut().unwrap() = last / c;
        grouped.push(c);
        let v = x.reshape(grouped.as_slice());
        if !x.requires_grad() {
            // No gradient wanted (targets, acting): the same arithmetic, in place, so
            // one buffer is allocated instead of seven.
            return tch::no_grad(|| {
                let mut t = v + &self.shift;
                let _ = t.tanh_();
                let _ = t.g_mul_(&self.half_l);
                let _ = t.g_sub_(&self.offset);
                let _ = t.round_();
                let _ = t.g_div_(&self.half_width);
                t.reshape(shape.as_slice())
            });
        }
        let bounded = (v + &self.shift).tanh() * &self.half_l - &self.offset;
        // round_ste(x) = x + stopgrad(round(x) - x)
        let delta = tch::no_grad(|| {
            let mut r = bounded.round();
            let _ = r.g_sub_(&bounded);
            r
        });
        ((bounded + delta) / &self.half_width).reshape(shape.as_slice())
    }

    /// Level index of every channel, `{0, ..., L_i - 1}`, of normalised codes
    /// `[..., d * c]`; returns `[..., d, c]` as i64.
    pub fn level_indices(&self, codes: &Tensor) -> Tensor {
        let shape = codes.size();
        let c = self.channels();
        let mut grouped = shape.clone();
        *grouped.last_mut().unwrap() /= c;
        grouped.push(c);
        (codes.reshape(grouped.as_slice()) * &self.half_width + &self.half_width)
            .round()
            .to_kind(Kind::Int64)
    }

    /// Code index per latent dimension, `sum_i level_i * basis_i` in `{0, ..., |C|-1}`,
    /// of normalised codes `[..., d * c]`; returns `[..., d]` as i64.
    pub fn indices(&self, codes: &Tensor) -> Tensor {
        (self.level_indices(codes) * &self.basis).sum_dim_intlist(-1, false, Kind::Int64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fused;

    /// [`Fsq::quantize`] with the kernels on.
    fn kernel(f: &Fsq, x: &Tensor) -> Tensor {
        fused::scope(true, || f.quantize(x))
    }

    #[test]
    fn even_level_grid_is_the_reference_grid() {
        let f = Fsq::new(&[8], tch::Device::Cpu);
        let x = Tensor::linspace(-20.0, 20.0, 2001, (Kind::Float, tch::Device::Cpu)).view([-1, 1]);
        let codes = f.quantize(&x);
        let uniq: Vec<f32> =
            Vec::try_from(codes.flatten(0, -1).unique_dim(0, true, false, false).0).unwrap();
        let want: Vec<f32> = (-4..4).map(|i| i as f32 / 4.0).collect();
        assert_eq!(uniq, want);
        let idx: Vec<i64> =
            Vec::try_from(f.indices(&codes.narrow(0, 0, 1)).flatten(0, -1)).unwrap();
        assert_eq!(idx, vec![0]);
    }

    /// Codes of the kernel and the composed ops, and the inputs whose bound lies within
    /// 1e-5 of a rounding boundary (where tanh's last bits may round either way).
    fn codes_and_ties(f: &Fsq, x: &Tensor) -> (Tensor, Tensor, Tensor) {
        let fused = kernel(f, x);
        let composed = f.quantize_composed(x);
        let c = f.channels();
        let mut grouped = x.size();
        *grouped.last_mut().unwrap() /= c;
        grouped.push(c);
        let v = x.to_kind(Kind::Double).reshape(grouped.as_slice());
        let b = (v + f.shift.to_kind(Kind::Double)).tanh() * f.half_l.to_kind(Kind::Double)
            - f.offset.to_kind(Kind::Double);
        let tie = ((&b - b.floor()) - 0.5).abs().lt(1e-5).reshape(x.size().as_slice());
        (fused, composed, tie)
    }

    fn assert_codes_match(f: &Fsq, x: &Tensor) {
        let (fused, composed, tie) = codes_and_ties(f, x);
        assert_eq!(fused.size(), composed.size());
        assert_eq!(fused.kind(), Kind::Float);
        let differ = fused.ne_tensor(&composed).logical_and(&tie.logical_not());
        let n = i64::try_from(differ.sum(Kind::Int64)).unwrap();
        assert_eq!(n, 0, "{n} codes differ away from a rounding boundary, levels {:?}", f.levels);
        let ties = i64::try_from(tie.sum(Kind::Int64)).unwrap();
        assert!(ties * 1000 < x.numel() as i64, "{ties} near-ties: the check compares little");
    }

    #[test]
    fn kernel_codes_match_the_composed_ops() {
        tch::manual_seed(7);
        let f = Fsq::new(&[8, 8], Device::Cpu);
        // Wide inputs (std 3) reach the saturated ends; rows of 512 as the walker latent.
        assert_codes_match(&f, &(Tensor::randn([300, 512], (Kind::Float, Device::Cpu)) * 3.0));
        // Three channels, a row of 15 (not a multiple of the vector length), 3-D input.
        let f = Fsq::new(&[8, 6, 5], Device::Cpu);
        assert_codes_match(&f, &(Tensor::randn([7, 33, 15], (Kind::Float, Device::Cpu)) * 2.0));
        // Non-contiguous input.
        let x = Tensor::randn([15, 40], (Kind::Float, Device::Cpu)).tr();
        assert_codes_match(&f, &x);
    }

    #[test]
    fn kernel_gradient_matches_the_composed_straight_through_gradient() {
        tch::manual_seed(8);
        let f = Fsq::new(&[8, 6, 5], Device::Cpu);
        let x = Tensor::randn([64, 3, 30], (Kind::Float, Device::Cpu)) * 2.0;
        let g = Tensor::randn([64, 3, 30], (Kind::Float, Device::Cpu));
        let grad = |q: fn(&Fsq, &Tensor) -> Tensor| {
            let leaf = x.copy().set_requires_grad(true);
            let y = q(&f, &leaf);
            assert!(y.requires_grad());
            (&y * &g).sum(Kind::Float).backward();
            (y.detach(), leaf.grad())
        };
        let (fused, dfused) = grad(kernel);
        let (_, dcomposed) = grad(Fsq::quantize_composed);
        let err = (&dfused - &dcomposed).abs().max().double_value(&[]);
        assert!(err < 1e-5, "max |d fused - d composed| = {err:e}");
        // The gradient path gives the codes the no-gradient path gives.
        let plain = tch::no_grad(|| kernel(&f, &x));
        assert!(!plain.requires_grad());
        assert!(fused.equal(&plain), "codes with and without a gradient differ");
    }

    #[test]
    fn kinds_the_kernel_does_not_take_use_the_composed_ops() {
        let f = Fsq::new(&[8, 8], Device::Cpu);
        let x = (Tensor::randn([16, 64], (Kind::Float, Device::Cpu)) * 2.0).to_kind(Kind::Double);
        assert!(kernel(&f, &x).equal(&f.quantize_composed(&x)));
    }

    #[test]
    fn index_uses_mixed_radix_basis() {
        let f = Fsq::new(&[8, 6, 5], tch::Device::Cpu);
        // Codes with level indices (7, 0, 4): 7 * 1 + 0 * 8 + 4 * 48 = 199.
        let codes = Tensor::from_slice(&[3.0f32 / 4.0, -1.0, 1.0]).view([1, 3]);
        let idx: Vec<i64> = Vec::try_from(f.indices(&codes).flatten(0, -1)).unwrap();
        assert_eq!(idx, vec![199]);
        assert_eq!(f.codebook_size(), 240);
    }
}
