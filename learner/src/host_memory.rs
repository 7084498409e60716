//! glibc `malloc` settings for libtorch's CPU tensors.
//!
//! libtorch allocates every CPU tensor with `posix_memalign` and frees it at once (it has
//! no caching allocator on CPU). With glibc's defaults the megabyte-sized activations of an
//! update cross the trim and mmap thresholds, so pages go back to the kernel and come back
//! zero-filled on the next update: ~10,000 page faults per update at walker-walk sizes
//! (measured with `/usr/bin/time -v`). Keeping freed memory in the heap removes most of
//! them; this is the same tuning PyTorch's CPU performance guide gets from jemalloc or
//! tcmalloc, without preloading another allocator. The cost is that the process keeps its
//! peak heap (up to `TRIM_THRESHOLD`) instead of returning it.

/// Allocations above this size come from `mmap` (glibc's largest allowed value, 32 MiB),
/// so activations and gradients are served from the heap.
const MMAP_THRESHOLD: i32 = 32 << 20;
/// Free memory at the top of the heap is returned to the kernel only above this size.
const TRIM_THRESHOLD: i32 = 1 << 30;
/// Extra heap requested from the kernel at each growth.
const TOP_PAD: i32 = 64 << 20;

/// Applies the settings above to this process (glibc only; elsewhere it does nothing).
/// Call it at start-up, before tensors are made. Returns whether all three were accepted.
pub fn keep_freed_memory() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt only changes allocator parameters.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
                && libc::mallopt(libc::M_TOP_PAD, TOP_PAD) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    false
}
