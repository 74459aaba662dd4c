//! The allocator's settings for training. Every matrix product of an update allocates its output
//! and gradients afresh (a 400 × 300 f32 gradient is 469 KiB). glibc serves blocks that large
//! with `mmap` and returns freed heap tops to the kernel, so each update took hundreds of page
//! faults on fresh zero pages (perf stat of the update bench, 600 updates: 464 000 page faults,
//! 5 900 with these settings; 7% less CPU time). [`keep_freed_memory`] has glibc keep freed
//! memory for reuse instead.

/// Serve blocks up to 32 MiB (glibc's largest setting) from the heap and keep up to 256 MiB
/// of freed memory in it, once per process. No effect where the C library is not glibc.
pub fn keep_freed_memory() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        #[cfg(all(target_os = "linux", target_env = "gnu"))]
        // SAFETY: `mallopt` only changes two of the allocator's thresholds; glibc takes its
        // lock for it, so it is safe to call while other threads allocate.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
            libc::mallopt(libc::M_TRIM_THRESHOLD, 256 << 20);
        }
    });
}
