-- Token expiry and revocation (Unix milliseconds; NULL: never expires / not revoked).
ALTER TABLE tokens ADD COLUMN expires_at BIGINT;
ALTER TABLE tokens ADD COLUMN revoked_at BIGINT;
