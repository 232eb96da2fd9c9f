-- Bytes each volume and atlas holds in the blob store, for the per-tenant quota
-- (max_stored_bytes_per_tenant). Rows stored before this migration count as 0.
ALTER TABLE volumes ADD COLUMN stored_bytes BIGINT NOT NULL DEFAULT 0;
ALTER TABLE atlases ADD COLUMN stored_bytes BIGINT NOT NULL DEFAULT 0;
