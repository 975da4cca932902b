-- laser2vec 0.1.0 → 0.2.0 (ALTER EXTENSION laser2vec UPDATE).
--
-- The SQL difference between the two generated install scripts (`cargo pgrx schema`) is one
-- new function; every other object, comment and grant is the same, and the 0.2.0 library
-- still exports every C symbol the 0.1.0 script names.

-- src/index/check.rs
CREATE FUNCTION "l2v_index_check"(
	"index" regclass /* crate :: collections :: Regclass */
) RETURNS jsonb /* pgrx :: JsonB */
STRICT VOLATILE PARALLEL RESTRICTED
LANGUAGE c /* Rust */
AS 'MODULE_PATHNAME', 'l2v_index_check_wrapper';

-- The l2v index's on-disk format changed (meta page version 1 → 2: leaf items carry the
-- row's ε-graph neighbours). The 0.2.0 library refuses a version-1 index at scan, insert and
-- check ("has no valid meta page ... REINDEX it"), so rebuild every l2v index of this
-- database now. An index already built by the 0.2.0 library (the library is replaced before
-- the SQL is updated) is rebuilt too, which is harmless. Other sessions' temporary indexes
-- cannot be rebuilt from here; they are gone when those sessions end. (No NOTICE: extension
-- scripts run with client_min_messages = warning.)
DO $$
DECLARE
    ix record;
BEGIN
    FOR ix IN
        SELECT n.nspname, c.relname
          FROM pg_catalog.pg_index i
          JOIN pg_catalog.pg_class c ON c.oid = i.indexrelid
          JOIN pg_catalog.pg_namespace n ON n.oid = c.relnamespace
          JOIN pg_catalog.pg_am a ON a.oid = c.relam
         WHERE a.amname = 'l2v' AND NOT pg_catalog.pg_is_other_temp_schema(c.relnamespace)
         ORDER BY c.oid
    LOOP
        EXECUTE pg_catalog.format('REINDEX INDEX %I.%I', ix.nspname, ix.relname);
    END LOOP;
END
$$;
