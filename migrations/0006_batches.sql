-- Batches (issue 12): one row per POST /v1/batches, its jobs point at it. `callback_sent` turns 1
-- exactly once, in the UPDATE that finds every job of the batch ended, so the batch callback is
-- sent once however many processes end its last jobs. `idempotency_key` and `request_hash` make a
-- repeated POST return the batch the first one made, as for jobs.
CREATE TABLE batches (
    id TEXT PRIMARY KEY,
    tenant TEXT NOT NULL,
    spec TEXT NOT NULL,
    items BIGINT NOT NULL,
    idempotency_key TEXT,
    request_hash TEXT NOT NULL,
    created_at BIGINT NOT NULL,
    callback_sent BIGINT NOT NULL DEFAULT 0
);
CREATE INDEX batches_tenant ON batches (tenant, created_at);
CREATE UNIQUE INDEX batches_idempotency ON batches (tenant, idempotency_key);

-- A job's batch and its place in it (0-based), and the job a retry was made from.
ALTER TABLE jobs ADD COLUMN batch_id TEXT;
ALTER TABLE jobs ADD COLUMN batch_item BIGINT;
ALTER TABLE jobs ADD COLUMN retry_of TEXT;
CREATE INDEX jobs_batch ON jobs (batch_id, batch_item);
