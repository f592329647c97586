//! CPU state hygiene after tract inference.
//!
//! tract's x86-64 kernels (AVX2 / AVX-512 assembly) return with the upper halves of the
//! vector registers dirty. The rest of this crate is compiled for baseline x86-64, i.e. legacy
//! SSE encodings, and on Intel cores every SSE instruction executed while the upper state is
//! dirty pays a transition / merge penalty. Measured here (`kprl-bench extract`, perf): the
//! extractor's post-processing (cell softmax: 19,500 `expf` calls per frame) took ~3 ms per
//! frame after a tract run instead of ~0.15 ms on its own. `VZEROUPPER` after each run clears
//! the state; it changes no value.

/// Clears the upper vector-register state (`VZEROUPPER`) when the CPU has AVX; a no-op
/// elsewhere. Call after every tract run, before plain Rust float code.
#[inline]
pub fn clear_upper_state() {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx") {
            // SAFETY: AVX is present (checked above); VZEROUPPER only zeroes bits 128+ of
            // the vector registers, which no Rust value lives in across this call.
            unsafe { vzeroupper() }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
unsafe fn vzeroupper() {
    std::arch::x86_64::_mm256_zeroupper();
}
