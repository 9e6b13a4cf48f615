-- Runs, their labels and their progress events (Postgres; migrations/sqlite has the
-- same tables for SQLite). Times are milliseconds since the epoch, JSON is text: the
-- two engines hold the same values in the same columns.

CREATE TABLE runs (
    -- Insertion order: newest first in listings, and the cursor of a page.
    seq            BIGINT  GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    id             TEXT    NOT NULL UNIQUE,
    status         TEXT    NOT NULL CHECK (status IN ('queued', 'running', 'succeeded', 'failed', 'canceled')),
    created_at_ms  BIGINT  NOT NULL,
    started_at_ms  BIGINT,
    finished_at_ms BIGINT,
    -- How many times a worker started the run (a restart re-runs an interrupted one).
    attempts       BIGINT  NOT NULL DEFAULT 0,
    -- The effective options as JSON (method filled in).
    options        TEXT    NOT NULL,
    frame_count    BIGINT  NOT NULL,
    width          BIGINT  NOT NULL,
    height         BIGINT  NOT NULL,
    -- The `result` object as JSON once the run succeeded.
    result         TEXT,
    error_code     TEXT,
    error_message  TEXT,
    -- Names of the stored pictures, as a JSON array.
    artifacts      TEXT    NOT NULL DEFAULT '[]'
);

CREATE INDEX runs_by_status ON runs (status, seq);
CREATE INDEX runs_by_created ON runs (created_at_ms);

CREATE TABLE run_labels (
    run_id TEXT NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
    key    TEXT NOT NULL,
    value  TEXT NOT NULL,
    PRIMARY KEY (run_id, key)
);

CREATE INDEX run_labels_by_pair ON run_labels (key, value);

-- Status and stage events of a run's last attempt, in order. The final
-- `result` or `error` event is derived from the run row itself.
CREATE TABLE events (
    run_id TEXT   NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
    seq    BIGINT NOT NULL,
    body   TEXT   NOT NULL,
    PRIMARY KEY (run_id, seq)
);
