//! Compute threads run at a lower scheduling priority (`nice`, key `compute_nice`) than the HTTP
//! threads, so that the API answers promptly while registrations use every core: the kernel
//! gives a waiting request the CPU before the next slice of a registration.

/// Lower the calling thread's priority to `nice` (0–19; 0 leaves it unchanged). Best effort: a
/// refusal by the OS is logged and ignored.
pub fn lower_current_thread(nice: i32) {
    if nice <= 0 {
        return;
    }
    #[cfg(target_os = "linux")]
    {
        // SAFETY: plain system calls on the calling thread's id; no memory is shared.
        let rc = unsafe {
            let tid = libc::gettid();
            libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, nice.min(19))
        };
        if rc != 0 {
            tracing::warn!(error = %std::io::Error::last_os_error(), "could not lower a compute thread's priority");
        }
    }
}

/// Build the global rayon pool (`threads`, 0 = one per core) with every thread at `nice`.
pub fn init_compute_pool(threads: usize, nice: i32) -> Result<(), rayon::ThreadPoolBuildError> {
    let mut b = rayon::ThreadPoolBuilder::new().start_handler(move |_| lower_current_thread(nice));
    if threads > 0 {
        b = b.num_threads(threads);
    }
    b.build_global()
}
