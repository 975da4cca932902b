-- laser2vec 0.5.0 -> 0.6.0 (ALTER EXTENSION laser2vec UPDATE).
--
-- No SQL object changes. The l2v index's on-disk format does (meta page version 2 -> 3): the
-- meta page holds the rows' principal axes, along which the leaves are split, and each
-- directory entry the leaf's box in those axes (the key of the anytime descent by distance).
-- The 0.6.0 library refuses a format-2 index at scan, insert and check ("has on-disk
-- format 2 ... REINDEX it"), so rebuild every l2v index of this database now. An index
-- already built by the 0.6.0 library (the library is replaced before the SQL is updated) is
-- rebuilt too, which is harmless. Other sessions' temporary indexes cannot be rebuilt from
-- here; they are gone when those sessions end. (No NOTICE: extension scripts run with
-- client_min_messages = warning.)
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
