//! The process's allocator settings: freed tensor memory stays in the allocator for the next
//! tensor instead of going back to the kernel.
//!
//! Why: every candle op allocates its output afresh (a CQL update makes hundreds of tensors of
//! 0.5–2 MB) and frees it a moment later. glibc serves blocks above its mmap threshold
//! (128 KiB at start, raised as big blocks are freed) with fresh mappings, and gives the free
//! top of its heaps back whenever more than its trim threshold lies there; both make the next
//! allocation of that size fault in and zero new pages. A profile of a CQL update on one
//! thread (2-core AMD EPYC, `perf record`) spent 19 % of its time in the kernel's page-fault
//! path; with the settings below 1 %, and the update rate rose from 5.1–6.0 to 6.6–7.7 per
//! second (alternating runs, candle's composed ops), from 6.0–6.2 to 9.1–10.0 with the ops of
//! [`crate::lean`]. How much a process gains depends on what it allocated before (glibc's
//! thresholds move), which is the other reason to fix them once at the start.
//!
//! The settings change where memory comes from, never a value: no result depends on them.
//! Resident memory stays at the peak working set instead of shrinking after it.

/// Largest block glibc serves from its heaps (its ceiling, `HEAP_MAX_SIZE / 2` on 64-bit);
/// bigger blocks still get their own mapping and go back to the kernel when freed.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const MMAP_THRESHOLD: i32 = 32 << 20;

/// Keep freed memory for reuse: glibc's mmap threshold at its ceiling and its heap trimming
/// off (`mallopt`). Call once at the start of `main`; elsewhere (other C libraries, other
/// systems) it does nothing. Returns whether the settings were applied.
pub fn keep_freed_memory() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt only changes glibc's allocation parameters; it is thread-safe and
        // takes plain integers.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}
