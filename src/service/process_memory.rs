//! The process' memory as the allocator sees it, for `/metrics`: what is allocated, and what is free
//! in the allocator's heaps. Resident memory well above the allocated bytes is memory the program
//! freed and the allocator kept (glibc keeps a heap per thread arena), not a leak;
//! [`release_free_memory`] hands those pages back (they stay in the heaps as free bytes, no longer
//! resident).

/// Allocator figures, in bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HeapFigures {
    /// Bytes in live allocations (small-block heap plus large mmap'd blocks).
    pub in_use: u64,
    /// Free bytes in the allocator's heaps: resident until released ([`release_free_memory`]).
    pub free: u64,
}

/// The allocator's figures, where the allocator reports them (glibc on Linux); `None` elsewhere.
pub fn heap_figures() -> Option<HeapFigures> {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallinfo2 only reads the allocator's statistics (glibc ≥ 2.33).
        let m = unsafe { libc::mallinfo2() };
        Some(HeapFigures { in_use: (m.uordblks + m.hblkhd) as u64, free: m.fordblks as u64 })
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        None
    }
}

/// Resident set size of this process in bytes (Linux), `None` where it cannot be read.
pub fn resident_bytes() -> Option<u64> {
    let statm = std::fs::read_to_string("/proc/self/statm").ok()?;
    let pages: u64 = statm.split_whitespace().nth(1)?.parse().ok()?;
    // SAFETY: sysconf has no preconditions.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
    u64::try_from(page).ok().map(|p| pages * p)
}

/// Return the allocator's free pages to the system (glibc `malloc_trim`, every arena). Called after
/// each job: a registration frees hundreds of MB across many threads' arenas, which glibc would
/// otherwise keep resident.
pub fn release_free_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim is thread-safe and only releases memory no allocation uses.
    unsafe {
        libc::malloc_trim(0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_live_allocation_is_counted_and_its_pages_are_resident() {
        const BLOCK: u64 = 256 << 20;
        // Other tests of this process allocate and free at the same time: one of a few tries sees
        // the block alone.
        let seen = (0..5).any(|_| {
            let Some(before) = heap_figures() else { return true };
            let block = vec![1u8; BLOCK as usize];
            let during = heap_figures().unwrap();
            let resident = resident_bytes().unwrap();
            std::hint::black_box(&block);
            drop(block);
            let after = heap_figures().unwrap();
            let grew = during.in_use.abs_diff(before.in_use + BLOCK) < BLOCK / 8;
            let shrank = (during.in_use - after.in_use.min(during.in_use)).abs_diff(BLOCK) < BLOCK / 8;
            grew && shrank && resident >= BLOCK
        });
        assert!(seen);
    }
}
