-- The job store. Written once for SQLite and PostgreSQL: TEXT, BIGINT only; JSON as TEXT;
-- times as Unix milliseconds.
CREATE TABLE tokens (
    hash TEXT PRIMARY KEY,
    tenant TEXT NOT NULL,
    name TEXT NOT NULL,
    created_at BIGINT NOT NULL
);

CREATE TABLE volumes (
    id TEXT PRIMARY KEY,
    tenant TEXT NOT NULL,
    info TEXT NOT NULL,
    blob_key TEXT NOT NULL,
    created_at BIGINT NOT NULL
);

CREATE TABLE atlases (
    id TEXT NOT NULL,
    tenant TEXT NOT NULL,
    info TEXT NOT NULL,
    created_at BIGINT NOT NULL,
    PRIMARY KEY (tenant, id)
);

CREATE TABLE jobs (
    id TEXT PRIMARY KEY,
    tenant TEXT NOT NULL,
    state TEXT NOT NULL,
    priority BIGINT NOT NULL,
    spec TEXT NOT NULL,
    idempotency_key TEXT,
    request_hash TEXT NOT NULL,
    attempts BIGINT NOT NULL,
    max_attempts BIGINT NOT NULL,
    lease_owner TEXT,
    lease_until BIGINT,
    not_before BIGINT NOT NULL,
    cancel_requested BIGINT NOT NULL,
    progress TEXT NOT NULL,
    summary TEXT,
    error TEXT,
    created_at BIGINT NOT NULL,
    started_at BIGINT,
    finished_at BIGINT,
    subject_volume_id TEXT NOT NULL,
    subject_mask_volume_id TEXT
);

CREATE UNIQUE INDEX jobs_idempotency ON jobs (tenant, idempotency_key);
CREATE INDEX jobs_queue ON jobs (state, priority, created_at);
CREATE INDEX jobs_tenant ON jobs (tenant, created_at);
