-- Drop sessions: one drone's approach over many batches, and the one decision it carries
-- (Postgres; the same as migrations/sqlite/0002_sessions.sql).

CREATE TABLE sessions (
    -- Insertion order: newest first in listings, and the cursor of a page.
    seq              BIGINT  GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    id               TEXT    NOT NULL UNIQUE,
    status           TEXT    NOT NULL CHECK (status IN ('active', 'closed')),
    created_at_ms    BIGINT  NOT NULL,
    last_batch_at_ms BIGINT,
    closed_at_ms     BIGINT,
    -- Why it closed, in words (the client, idle, ...).
    close_reason     TEXT,
    -- Batches posted so far; a batch's number in its session is this count when it came.
    batches          BIGINT  NOT NULL DEFAULT 0,
    -- The run options every batch shares, as posted (JSON object).
    options          TEXT    NOT NULL,
    -- vlm_interval_s, hysteresis, evidence (JSON).
    settings         TEXT    NOT NULL,
    -- The decision as JSON, and the number of the batch that made it (batches decided
    -- out of order, or again after a restart, do not go back in time).
    decision         TEXT,
    decided_batch    BIGINT  NOT NULL DEFAULT 0,
    -- Alerts as a JSON array, latest first, capped.
    alerts           TEXT    NOT NULL DEFAULT '[]',
    -- The refined prompts of the last VLM round (JSON array), and when it ran.
    prompts          TEXT,
    vlm_at_ms        BIGINT,
    -- The position of the first batch that carried one (JSON), the origin of the ground plane.
    origin           TEXT
);

CREATE INDEX sessions_by_status ON sessions (status, seq);
CREATE INDEX sessions_by_last_batch ON sessions (status, last_batch_at_ms);

CREATE TABLE session_labels (
    session_id TEXT NOT NULL REFERENCES sessions (id) ON DELETE CASCADE,
    key        TEXT NOT NULL,
    value      TEXT NOT NULL,
    PRIMARY KEY (session_id, key)
);

CREATE INDEX session_labels_by_pair ON session_labels (key, value);

-- A session's batches are runs; deleting a session deletes them (the store does, with their files).
ALTER TABLE runs ADD COLUMN session_id TEXT REFERENCES sessions (id);
ALTER TABLE runs ADD COLUMN session_batch BIGINT;
-- The session's decision after this batch (JSON).
ALTER TABLE runs ADD COLUMN decision TEXT;

CREATE INDEX runs_by_session ON runs (session_id, seq);
