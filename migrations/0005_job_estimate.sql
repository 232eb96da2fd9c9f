-- Each job's estimated peak memory (bytes) and run time (seconds), computed at POST /v1/jobs
-- (service::job_limits::cost_model). Workers reserve the memory before they start a job and claim
-- only jobs that fit their free budget. Rows stored before this migration have 0: a worker
-- reserves max_job_memory_bytes for them.
ALTER TABLE jobs ADD COLUMN estimated_memory_bytes BIGINT NOT NULL DEFAULT 0;
ALTER TABLE jobs ADD COLUMN estimated_seconds BIGINT NOT NULL DEFAULT 0;
