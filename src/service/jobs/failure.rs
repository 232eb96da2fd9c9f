//! Why a job attempt ends without results: one enum and one table (like
//! [`ApiError::code_and_status`](crate::service::error::ApiError::code_and_status)) giving each
//! failure its stable `error.code` and whether the job is tried again.

use crate::service::store::{now_ms, Finish, JobFailure};

/// Whether a failure ends the job or queues it again.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Retry {
    /// The job fails now.
    Never,
    /// The job is queued again after a back-off (2 s, 4 s, 8 s … by attempt), up to `max_attempts`.
    Backoff,
}

/// The stable codes of a failed job's `error.code`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JobFailureCode {
    /// An input (atlas, volume, stored blob) is gone.
    InputMissing,
    /// The job or blob store did not answer.
    StoreUnavailable,
    /// A test failure point.
    Injected,
    /// No thread could be started for the computation.
    NoThread,
    /// The computation panicked (the cause is in the log).
    InternalPanic,
    /// An input does not decode.
    InvalidInput,
    /// The parameters were refused by the pipeline.
    InvalidParams,
    /// The registration failed on the images.
    RegistrationFailed,
    /// The morphed mesh's quality could not be computed.
    MeshQualityFailed,
    /// Results could not be written.
    WriteFailed,
    /// The job ran longer than `job_timeout_seconds`.
    TimedOut,
    /// The worker running the job stopped answering and no attempts are left (set by the store).
    LeaseExpired,
    /// The job's estimated memory is more than the claiming worker's whole job budget.
    OverWorkerBudget,
    /// The FE model (`fe_model` option) could not be written or solved.
    FeModelFailed,
}

impl JobFailureCode {
    /// Every code, in table order.
    pub const ALL: [Self; 14] = [
        Self::InputMissing,
        Self::StoreUnavailable,
        Self::Injected,
        Self::NoThread,
        Self::InternalPanic,
        Self::InvalidInput,
        Self::InvalidParams,
        Self::RegistrationFailed,
        Self::MeshQualityFailed,
        Self::WriteFailed,
        Self::TimedOut,
        Self::LeaseExpired,
        Self::OverWorkerBudget,
        Self::FeModelFailed,
    ];

    /// The table: the code clients see and whether the job is tried again.
    pub fn code_and_retry(self) -> (&'static str, Retry) {
        use JobFailureCode::*;
        match self {
            InputMissing => ("input_missing", Retry::Never),
            StoreUnavailable => ("store_unavailable", Retry::Backoff),
            Injected => ("injected", Retry::Backoff),
            NoThread => ("no_thread", Retry::Backoff),
            InternalPanic => ("internal_panic", Retry::Never),
            InvalidInput => ("invalid_input", Retry::Never),
            InvalidParams => ("invalid_params", Retry::Never),
            RegistrationFailed => ("registration_failed", Retry::Never),
            MeshQualityFailed => ("mesh_quality_failed", Retry::Never),
            WriteFailed => ("write_failed", Retry::Backoff),
            TimedOut => ("timed_out", Retry::Never),
            LeaseExpired => ("lease_expired", Retry::Never),
            OverWorkerBudget => ("over_worker_budget", Retry::Never),
            FeModelFailed => ("fe_model_failed", Retry::Never),
        }
    }

    /// The stable code.
    pub fn code(self) -> &'static str {
        self.code_and_retry().0
    }

    /// The stored failure.
    pub fn failure(self, message: impl std::fmt::Display) -> JobFailure {
        JobFailure { code: self.code().into(), message: message.to_string() }
    }

    /// How attempt number `attempt` (1 for the first) ends with this failure.
    pub fn finish(self, attempt: u64, message: impl std::fmt::Display) -> Finish {
        match self.code_and_retry().1 {
            Retry::Never => Finish::Failed(self.failure(message)),
            Retry::Backoff => Finish::Retry {
                failure: self.failure(message),
                not_before_ms: now_ms() + (1000i64 << attempt.min(10)),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_are_unique_snake_case() {
        let mut seen = std::collections::HashSet::new();
        for c in JobFailureCode::ALL {
            let code = c.code();
            assert!(code.chars().all(|ch| ch.is_ascii_lowercase() || ch == '_'), "{code}");
            assert!(seen.insert(code), "{code} twice");
        }
        assert!(matches!(JobFailureCode::WriteFailed.finish(1, "x"), Finish::Retry { .. }));
        assert!(matches!(JobFailureCode::InvalidInput.finish(1, "x"), Finish::Failed(_)));
    }
}
