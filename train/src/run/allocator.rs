//! The C allocator's settings for training and sampling.
//!
//! glibc's malloc serves every request above its mmap threshold (at most 32 MiB) with a
//! fresh `mmap` and gives it back with `munmap` when it is freed. A stage-1 step at the
//! paper's sizes allocates and frees tensors of up to 267 MB many times over, so the kernel
//! faults in and zeroes each of them page by page, every step: the step's profile had about
//! a tenth of its time in page faults and page clearing. [`keep_freed_memory`] turns
//! malloc's use of mmap off for the main heap (`M_MMAP_MAX = 0`: large blocks come from it)
//! and turns trimming off (`M_TRIM_THRESHOLD = -1`, mallopt(3): "disables trimming
//! completely"), so that freed buffers stay in the process and the next step reuses them.
//! (A threshold of 2 GiB, the largest positive one, was not enough: at the end of a step
//! more than 2 GiB of freed activations coalesce at the top of the heap, glibc gave them
//! back, and the next step faulted in 2.7 GB again.) The tensors of a step are allocated on the thread that runs it;
//! a thread arena (rayon's, the loader's) still maps a block larger than its 64 MiB heap. It
//! changes no result, only where the memory comes from, at a price: the process keeps its
//! peak heap until it exits (measured: peak RSS of a stage-1 step at the paper's sizes 4.2
//! GB instead of 2.7 GB, PyTorch's 4.7 GB).

/// Keeps freed large allocations in the process for reuse (glibc; elsewhere nothing).
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets two of malloc's parameters
    unsafe {
        libc::mallopt(libc::M_MMAP_MAX, 0);
        libc::mallopt(libc::M_TRIM_THRESHOLD, -1);
    }
}
