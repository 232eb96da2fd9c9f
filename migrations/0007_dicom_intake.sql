-- DICOM received by C-STORE or STOW-RS (issue 11), grouped into series.
--
-- A series revision is `open` while instances arrive; `series_quiet_seconds` after its last new
-- instance the process that holds its spool (`node`) claims it (`closing`, `claimed_at`), makes a
-- volume of it and routes it (`closed`, or `failed` with `error`). An instance that arrives once no
-- revision of its series is open opens the next revision, which holds every instance received for
-- the series so far. At most one revision of a series is open (the partial unique index).
CREATE TABLE dicom_series (
    id TEXT PRIMARY KEY,
    tenant TEXT NOT NULL,
    series_instance_uid TEXT NOT NULL,
    revision BIGINT NOT NULL,
    state TEXT NOT NULL,
    node TEXT NOT NULL,
    arrival TEXT NOT NULL,
    instances BIGINT NOT NULL,
    opened_at BIGINT NOT NULL,
    last_instance_at BIGINT NOT NULL,
    claimed_at BIGINT,
    closed_at BIGINT,
    volume_id TEXT,
    job_id TEXT,
    route TEXT,
    error TEXT
);
CREATE UNIQUE INDEX dicom_series_revision ON dicom_series (tenant, series_instance_uid, revision);
CREATE UNIQUE INDEX dicom_series_one_open ON dicom_series (tenant, series_instance_uid) WHERE state = 'open';
CREATE INDEX dicom_series_quiet ON dicom_series (node, state, last_instance_at);
CREATE INDEX dicom_series_tenant ON dicom_series (tenant, opened_at);

-- Every instance received for a series (the newest bytes of each SOP Instance UID); its file is
-- in the node's spool, named by the UIDs.
CREATE TABLE dicom_instances (
    tenant TEXT NOT NULL,
    series_instance_uid TEXT NOT NULL,
    sop_instance_uid TEXT NOT NULL,
    sha256 TEXT NOT NULL,
    bytes BIGINT NOT NULL,
    received_at BIGINT NOT NULL,
    PRIMARY KEY (tenant, series_instance_uid, sop_instance_uid)
);

-- Results sent back into the PACS: one row per (succeeded job, peer of its `send_results_to`),
-- `pending` until delivered (`sent`), retried with back-off (`next_at`); `sending` while a process
-- holds it (`claimed_at`; a stale claim is taken again).
CREATE TABLE dicom_exports (
    id TEXT PRIMARY KEY,
    job_id TEXT NOT NULL,
    tenant TEXT NOT NULL,
    peer TEXT NOT NULL,
    state TEXT NOT NULL,
    attempts BIGINT NOT NULL,
    next_at BIGINT NOT NULL,
    claimed_at BIGINT,
    sent_at BIGINT,
    instances BIGINT NOT NULL,
    error TEXT,
    created_at BIGINT NOT NULL
);
CREATE UNIQUE INDEX dicom_exports_job_peer ON dicom_exports (job_id, peer);
CREATE INDEX dicom_exports_due ON dicom_exports (state, next_at);
