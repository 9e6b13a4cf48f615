-- A running run's lease: the replica that runs it, and until when its claim holds
-- unless renewed. A replica that dies stops renewing; once the lease has expired
-- another replica queues the run again and runs it (the same as migrations/sqlite).
ALTER TABLE runs ADD COLUMN lease_owner TEXT;
ALTER TABLE runs ADD COLUMN lease_expires_at_ms BIGINT;

CREATE INDEX runs_by_lease ON runs (status, lease_expires_at_ms);
