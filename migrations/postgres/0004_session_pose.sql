-- The pose a session's batches found (JSON, see session::SessionPose): the next
-- batch's stated camera is corrected by it; null for sessions from before it was kept.
ALTER TABLE sessions ADD COLUMN pose TEXT;
