-- Leases: which server does a job only one may do at a time (the training scheduler).
-- The holder renews its lease well before it expires; a holder that dies stops renewing,
-- and another server takes the lease once it has expired.
CREATE TABLE leases (
    name           TEXT PRIMARY KEY NOT NULL,
    -- host:pid:random of the server process holding it
    holder         TEXT NOT NULL,
    acquired_at_ms BIGINT NOT NULL,
    expires_at_ms  BIGINT NOT NULL
);
