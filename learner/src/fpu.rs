//! Denormal floats flushed to zero while the networks train.
//!
//! As training goes on, some of Adam's second moments, gradients and activations fall below
//! `f32::MIN_POSITIVE` (about 1.2e-38). x86 handles such subnormal operands in microcode, tens of
//! times slower than normal ones: a 50-episode Reacher run took 106 s with them and 67 s
//! without (docs/experiments.md, "In real runs: subnormal floats"). PyTorch sets the same flags
//! for the same reason (`torch.set_flush_denormal`). The guard sets them for the current thread
//! only and restores the previous mode when dropped, so MuJoCo's physics on the same thread is
//! left as it was.

/// Flush-to-zero and denormals-are-zero on this thread while alive (x86-64: MXCSR bits FTZ and
/// DAZ; aarch64: FPCR.FZ; elsewhere nothing).
#[derive(Debug)]
#[must_use = "the mode is restored when the guard is dropped"]
pub struct FlushDenormals {
    #[cfg_attr(not(any(target_arch = "x86_64", target_arch = "aarch64")), allow(dead_code))]
    saved: u64,
}

impl FlushDenormals {
    #[cfg(target_arch = "x86_64")]
    pub fn new() -> Self {
        const FTZ: u32 = 1 << 15;
        const DAZ: u32 = 1 << 6;
        let mut csr: u32 = 0;
        // SAFETY: stmxcsr/ldmxcsr read and write this thread's SSE control register; setting FTZ
        // and DAZ changes only how subnormal values are rounded, never memory or control flow.
        unsafe {
            std::arch::asm!("stmxcsr [{}]", in(reg) &mut csr, options(nostack, preserves_flags));
            let set = csr | FTZ | DAZ;
            std::arch::asm!("ldmxcsr [{}]", in(reg) &set, options(nostack, preserves_flags, readonly));
        }
        Self { saved: csr as u64 }
    }

    #[cfg(target_arch = "aarch64")]
    pub fn new() -> Self {
        const FZ: u64 = 1 << 24;
        let fpcr: u64;
        // SAFETY: reads and writes this thread's floating-point control register (FZ only).
        unsafe {
            std::arch::asm!("mrs {}, fpcr", out(reg) fpcr, options(nomem, nostack, preserves_flags));
            std::arch::asm!("msr fpcr, {}", in(reg) fpcr | FZ, options(nomem, nostack, preserves_flags));
        }
        Self { saved: fpcr }
    }

    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    pub fn new() -> Self {
        Self { saved: 0 }
    }
}

impl Default for FlushDenormals {
    fn default() -> Self {
        Self::new()
    }
}

impl Drop for FlushDenormals {
    fn drop(&mut self) {
        #[cfg(target_arch = "x86_64")]
        {
            let csr = self.saved as u32;
            // SAFETY: restores the value read in `new`.
            unsafe { std::arch::asm!("ldmxcsr [{}]", in(reg) &csr, options(nostack, preserves_flags, readonly)) };
        }
        #[cfg(target_arch = "aarch64")]
        // SAFETY: restores the value read in `new`.
        unsafe {
            std::arch::asm!("msr fpcr, {}", in(reg) self.saved, options(nomem, nostack, preserves_flags))
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::hint::black_box;

    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    #[test]
    fn subnormals_are_flushed_inside_the_guard_and_kept_after_it() {
        let tiny = black_box(f32::MIN_POSITIVE);
        let half = black_box(0.5f32);
        assert!((tiny * half).is_subnormal(), "default mode keeps subnormal results");
        {
            let _ftz = FlushDenormals::new();
            assert_eq!(black_box(tiny) * black_box(half), 0.0);
            let nested = FlushDenormals::new();
            drop(nested);
            assert_eq!(black_box(tiny) * black_box(half), 0.0, "a nested guard restores the flushing mode");
        }
        assert!((black_box(tiny) * black_box(half)).is_subnormal(), "the mode is restored on drop");
    }
}
