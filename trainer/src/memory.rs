//! The allocator setting of a training process.
//!
//! libtorch takes CPU tensor memory from glibc's malloc. With glibc's defaults, a freed block
//! above the (adaptive) mmap threshold goes back to the kernel, and so does free memory at the
//! top of the heap beyond the trim threshold; every training step then allocates its
//! activations again and the kernel zero-fills and faults them in once more. On the 2-core
//! development VM that was about 12 % of a swin-micro CPU step (`scripts/bench-trainer.sh`,
//! README "Training"; that script gives PyTorch these same two values through glibc's
//! `MALLOC_MMAP_THRESHOLD_`/`MALLOC_TRIM_THRESHOLD_`, so keep them equal). A training step's
//! peak is reached again every step, so keeping the memory is no loss; a long-running server,
//! whose load varies, keeps glibc's defaults (`mcrl serve` does not call this).

/// Largest block glibc may serve from the heap (bigger ones are mmapped, as before).
const MMAP_THRESHOLD: i32 = 1 << 30;
/// glibc's own ceiling for a fixed mmap threshold where a larger one is refused.
const MMAP_THRESHOLD_FALLBACK: i32 = 32 << 20;

/// Keeps freed tensor memory in the process for the next step instead of returning it to the
/// kernel. Process-wide; call it once, early, in a process that trains or embeds. Returns
/// whether the setting took (false on platforms other than glibc Linux).
pub fn keep_freed_tensor_memory() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt only changes malloc's parameters; it is safe to call at any time.
        unsafe {
            let mmap = libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
                || libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD_FALLBACK) == 1;
            // Only with the threshold fixed: a trim threshold alone disables glibc's adaptive
            // mmap threshold and leaves it at 128 KiB (measured: half the speed).
            mmap && libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

#[cfg(test)]
mod tests {
    #[test]
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    fn glibc_takes_the_setting() {
        assert!(super::keep_freed_tensor_memory());
    }
}
