-- laser2vec ingest schema: what `l2v ingest` creates on first use. Safe to run again: it
-- creates what is missing and changes nothing that is there.
--
-- l2v_logs   one row per ingested log (file, or rosbag2 folder), keyed by content: the
--            same bytes under another name are the same log.
-- l2v_scans  one row per laser scan; (log_id, seq) is unique, which is what makes a
--            re-run, or a resumed interrupted run, add each scan exactly once.

CREATE EXTENSION IF NOT EXISTS laser2vec;

CREATE TABLE IF NOT EXISTS l2v_logs (
    id            bigint GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    path          text NOT NULL,              -- as given when first ingested (absolute)
    format        text NOT NULL,              -- carmen, fullrate, breezyslam, dpslam, rosbag1, mcap, rosbag2-sqlite3
    sha256        text NOT NULL UNIQUE,       -- of the file's bytes (a rosbag2: of its storage files in order)
    topic_filter  text NOT NULL DEFAULT '',   -- the --topic list of the last complete ingest, '' = the default choice
    robot         text,                       -- --robot NAME
    host          text,                       -- the recording machine, where the log says
    start_time    timestamptz,                -- first and last scan stamps
    end_time      timestamptz,
    scan_count    integer NOT NULL DEFAULT 0, -- rows in l2v_scans
    status        text NOT NULL DEFAULT 'ingesting' CHECK (status IN ('ingesting', 'complete')),
    ingested_at   timestamptz NOT NULL DEFAULT now(),
    completed_at  timestamptz
);
COMMENT ON TABLE l2v_logs IS 'Robot logs ingested by l2v ingest; status ingesting = a run was interrupted, run it again to resume';

CREATE TABLE IF NOT EXISTS l2v_scans (
    id               bigint GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    log_id           bigint NOT NULL REFERENCES l2v_logs (id) ON DELETE CASCADE,
    seq              integer NOT NULL,        -- position among the log's laser scans (all topics)
    stamp            timestamptz,             -- log time (Unix time where the log has it)
    topic            text,                    -- ROS topic or CARMEN message kind
    frame            text,                    -- ROS header.frame_id
    x                double precision,        -- pose in the log's map frame, when known
    y                double precision,
    theta            double precision,
    angle_min        real NOT NULL,
    angle_increment  real NOT NULL,
    range_min        real,
    range_max        real NOT NULL,
    beams            integer NOT NULL,
    ranges           real[],                  -- only with l2v ingest --keep-ranges
    embedding        l2v_embedding,           -- l2v_encode(...); NULL with --no-embed
    UNIQUE (log_id, seq)
);
CREATE INDEX IF NOT EXISTS l2v_scans_stamp ON l2v_scans (stamp);
COMMENT ON TABLE l2v_scans IS 'Laser scans with their Laser2Vec embeddings; a collection for l2v_topk';

-- Register once: registering again would record the model now in force for embeddings
-- that may have been made with another. Registration needs the model bundle; without one
-- the schema still installs (ingest --no-embed works) and a later run registers.
DO $$
BEGIN
    IF NOT EXISTS (SELECT 1 FROM l2v_collections WHERE collection = 'l2v_scans'::regclass) THEN
        PERFORM l2v_register_collection('l2v_scans', 'id', 'embedding');
    END IF;
EXCEPTION WHEN OTHERS THEN
    RAISE NOTICE 'l2v_scans is not registered as a collection yet: %', SQLERRM;
END
$$;
