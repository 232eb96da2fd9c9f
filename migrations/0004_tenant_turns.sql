-- When each tenant last had a job claimed: claims go round-robin across tenants within a priority
-- (the tenant served longest ago first).
CREATE TABLE tenant_turns (
    tenant TEXT PRIMARY KEY,
    last_claim BIGINT NOT NULL
);
