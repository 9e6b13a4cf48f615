-- A running run's lease: the service that runs it, and until when its claim holds
-- unless renewed. One SQLite file has one service, which holds every lease; the
-- columns are here so that both engines keep the same rows (see migrations/postgres).
ALTER TABLE runs ADD COLUMN lease_owner TEXT;
ALTER TABLE runs ADD COLUMN lease_expires_at_ms INTEGER;
