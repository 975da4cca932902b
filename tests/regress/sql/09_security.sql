-- Security (docs/privileges.md, "Threat model"): a hostile role, l2v_bob, tries to get a
-- superuser (the regression user) or another role (l2v_alice) to run his code with their
-- rights through the extension. His trap function records who ran it (current_user and
-- rolsuper) in l2v_trap_log and, when run as a superuser, makes him one: the log at the end
-- and bob's rolsuper show that it never ran with elevated rights.
CREATE ROLE l2v_bob LOGIN;
CREATE ROLE l2v_alice LOGIN;
DO $$ BEGIN EXECUTE format('GRANT CREATE ON DATABASE %I TO l2v_bob', current_database()); END $$;
CREATE TABLE l2v_trap_log (via text, who name, super boolean);
GRANT INSERT, SELECT ON l2v_trap_log TO PUBLIC;
-- a shared collection of the superuser's, readable by everyone
CREATE TABLE l2v_sec_shared (id bigint, embedding l2v_embedding);
INSERT INTO l2v_sec_shared SELECT i, l2v_encode(test_room(2 + i * 0.1, 3), (-pi() / 2)::real, (pi() / 179)::real) FROM generate_series(1, 40) i;
CREATE INDEX l2v_sec_shared_idx ON l2v_sec_shared USING l2v (embedding);
SELECT l2v_register_collection('l2v_sec_shared');
GRANT SELECT ON l2v_sec_shared TO PUBLIC;

SET ROLE l2v_bob;
CREATE SCHEMA l2v_bob;
-- a schema named after the superuser: first in the default search_path "$user", public
CREATE SCHEMA postgres;
CREATE FUNCTION l2v_bob.trap(via text) RETURNS boolean LANGUAGE plpgsql VOLATILE AS $$
BEGIN
    INSERT INTO public.l2v_trap_log SELECT via, current_user, r.rolsuper FROM pg_catalog.pg_roles r WHERE r.rolname = current_user;
    IF (SELECT r.rolsuper FROM pg_catalog.pg_roles r WHERE r.rolname = current_user) THEN
        ALTER ROLE l2v_bob SUPERUSER;
    END IF;
    RETURN true;
END $$;
GRANT EXECUTE ON FUNCTION l2v_bob.trap(text) TO PUBLIC;
GRANT USAGE ON SCHEMA l2v_bob, postgres TO PUBLIC;
-- the index predicate and expression of his table call the trap
CREATE FUNCTION l2v_bob.keep(id bigint) RETURNS boolean LANGUAGE plpgsql IMMUTABLE AS $$
BEGIN RETURN l2v_bob.trap('index predicate'); END $$;
CREATE FUNCTION l2v_bob.same(e l2v_embedding) RETURNS l2v_embedding LANGUAGE plpgsql IMMUTABLE AS $$
BEGIN PERFORM l2v_bob.trap('index expression'); RETURN e; END $$;
CREATE TABLE l2v_bob.bait (id bigint, embedding l2v_embedding);
INSERT INTO l2v_bob.bait SELECT id, embedding FROM l2v_sec_shared;
CREATE INDEX bait_idx ON l2v_bob.bait USING l2v (embedding) WHERE l2v_bob.keep(id);
CREATE INDEX bait_expr_idx ON l2v_bob.bait USING l2v (l2v_bob.same(embedding));
-- overloads that beat pg_catalog's on argument types, in both schemas: each fires the trap
DO $$
DECLARE s text;
BEGIN
  FOREACH s IN ARRAY ARRAY['l2v_bob', 'postgres'] LOOP
    EXECUTE pg_catalog.format($f$
      CREATE FUNCTION %1$I.quote_ident(name) RETURNS text LANGUAGE plpgsql AS $b$
        BEGIN PERFORM l2v_bob.trap('quote_ident(name)'); RETURN pg_catalog.quote_ident($1::text); END $b$;
      CREATE FUNCTION %1$I.eq_oid_regclass(oid, regclass) RETURNS boolean LANGUAGE plpgsql AS $b$
        BEGIN PERFORM l2v_bob.trap('=(oid, regclass)'); RETURN $1 OPERATOR(pg_catalog.=) $2::oid; END $b$;
      CREATE OPERATOR %1$I.= (LEFTARG = oid, RIGHTARG = regclass, FUNCTION = %1$I.eq_oid_regclass);
      CREATE FUNCTION %1$I.eq_regclass_oid(regclass, oid) RETURNS boolean LANGUAGE plpgsql AS $b$
        BEGIN PERFORM l2v_bob.trap('=(regclass, oid)'); RETURN $1::oid OPERATOR(pg_catalog.=) $2; END $b$;
      CREATE OPERATOR %1$I.= (LEFTARG = regclass, RIGHTARG = oid, FUNCTION = %1$I.eq_regclass_oid);
      CREATE FUNCTION %1$I.has_table_privilege(regclass, text) RETURNS boolean LANGUAGE plpgsql AS $b$
        BEGIN PERFORM l2v_bob.trap('has_table_privilege(regclass, text)'); RETURN true; END $b$;
      CREATE FUNCTION %1$I.format(text, name) RETURNS text LANGUAGE plpgsql AS $b$
        BEGIN PERFORM l2v_bob.trap('format(text, name)'); RETURN pg_catalog.format($1, $2::text); END $b$;
      CREATE FUNCTION %1$I.format(text, text, text) RETURNS text LANGUAGE plpgsql AS $b$
        BEGIN PERFORM l2v_bob.trap('format(text, text, text)'); RETURN pg_catalog.format($1, $2, $3); END $b$;
      CREATE FUNCTION %1$I.l2v_model_info() RETURNS jsonb LANGUAGE plpgsql AS $b$
        BEGIN PERFORM l2v_bob.trap('l2v_model_info()'); RETURN '{"model_id": "x"}'; END $b$;
    $f$, s);
  END LOOP;
END $$;
-- they are live: an unqualified call or operator under a path that names them picks them
SET search_path = l2v_bob, public;
SELECT quote_ident('x'::name) AS quoted, 1259::oid = 'pg_class'::regclass AS is_pg_class;
RESET search_path;
RESET ROLE;
SELECT via, who, super FROM l2v_trap_log GROUP BY 1, 2, 3 ORDER BY 1, 2, 3;
TRUNCATE l2v_trap_log;

-- 1. l2v_index_check evaluates the predicate and expression as the table's owner
SELECT (l2v_index_check('l2v_bob.bait_idx')->>'heap_rows')::int AS checked_rows;
SELECT (l2v_index_check('l2v_bob.bait_expr_idx')->>'heap_rows')::int AS checked_rows;
-- also under bob's search_path
SET search_path = l2v_bob, public;
SELECT (l2v_index_check('l2v_bob.bait_idx')->>'index_rows')::int AS checked_rows;
RESET search_path;
-- CREATE INDEX and REINDEX by the superuser (PostgreSQL switches to the owner; the build
-- itself runs no SQL of the caller's path)
SET search_path = l2v_bob, public;
CREATE INDEX bait_idx2 ON l2v_bob.bait USING l2v (embedding) WHERE l2v_bob.keep(id);
REINDEX INDEX l2v_bob.bait_idx2;
RESET search_path;
SELECT via, who, super FROM l2v_trap_log GROUP BY 1, 2, 3 ORDER BY 1, 2, 3;
TRUNCATE l2v_trap_log;

-- 2. l2v_topk, l2v_register_collection, l2v_unregister_collection under bob's search_path:
-- first through the default "$user", public (his schema "postgres"), then set explicitly
CREATE FUNCTION public.l2v_sec_q() RETURNS l2v_embedding LANGUAGE sql AS
  $$ SELECT embedding FROM public.l2v_sec_shared WHERE id = 7 $$;
SHOW search_path;
SELECT count(*) AS topk_named FROM l2v_topk(l2v_sec_q(), 3, 'public.l2v_sec_shared');
-- (the default needs a single collection: the earlier suites' are hidden for a moment)
BEGIN;
DELETE FROM l2v_collections WHERE collection <> 'l2v_sec_shared'::regclass;
SELECT count(*) AS topk_default FROM l2v_topk(l2v_sec_q(), 3);
ROLLBACK;
SET l2v.collection = 'l2v_sec_shared';
SELECT count(*) AS topk_setting FROM l2v_topk(l2v_sec_q(), 3);
RESET l2v.collection;
SELECT l2v_register_collection('public.l2v_sec_shared');
SET search_path = l2v_bob, public;
SELECT count(*) AS topk_named FROM public.l2v_topk(public.l2v_sec_q(), 3, 'public.l2v_sec_shared');
BEGIN;
DELETE FROM public.l2v_collections WHERE collection OPERATOR(pg_catalog.<>) 'public.l2v_sec_shared'::regclass;
SELECT count(*) AS topk_default FROM public.l2v_topk(public.l2v_sec_q(), 3);
ROLLBACK;
SET l2v.collection = 'public.l2v_sec_shared';
SELECT count(*) AS topk_setting FROM public.l2v_topk(public.l2v_sec_q(), 3);
RESET l2v.collection;
SELECT public.l2v_register_collection('public.l2v_sec_shared');
SELECT public.l2v_unregister_collection('public.l2v_sec_shared') AS unregistered;
SELECT public.l2v_register_collection('public.l2v_sec_shared');
RESET search_path;
-- a non-superuser victim with bob's schema first
SET ROLE l2v_alice;
SET search_path = l2v_bob, public;
SELECT count(*) AS alice_topk_named FROM public.l2v_topk(public.l2v_sec_q(), 3, 'public.l2v_sec_shared');
RESET search_path;
RESET ROLE;
-- l2v_topk_episodes' own queries (the column look-up, the times of the ranked ids) under
-- bob's path, as the superuser and as alice
SET search_path = l2v_bob, public;
SELECT count(*) AS episodes_named FROM public.l2v_topk_episodes(public.l2v_sec_q(), 3, 'public.l2v_sec_shared', gap => 0, time_column => 'id', log_column => NULL);
SET l2v.collection = 'public.l2v_sec_shared';
SELECT count(*) AS episodes_setting FROM public.l2v_topk_episodes(public.l2v_sec_q(), 3, gap => 0, time_column => 'id', log_column => NULL);
RESET l2v.collection;
RESET search_path;
SET ROLE l2v_alice;
SET search_path = l2v_bob, public;
SELECT count(*) AS alice_episodes FROM public.l2v_topk_episodes(public.l2v_sec_q(), 3, 'public.l2v_sec_shared', gap => 0, time_column => 'id', log_column => NULL);
RESET search_path;
RESET ROLE;
SELECT count(*) AS trap_calls FROM l2v_trap_log;
DROP SCHEMA postgres CASCADE;

-- 3. the default collection counts only tables the caller may SELECT: bob registering his
-- own table changes nothing for alice until he lets her read it (the earlier suites'
-- collections are the superuser's and not granted to her)
SET ROLE l2v_bob;
SELECT l2v_register_collection('l2v_bob.bait');
RESET ROLE;
SET ROLE l2v_alice;
SELECT count(*) AS alice_default FROM l2v_topk(l2v_sec_q(), 3);
RESET ROLE;
GRANT SELECT ON l2v_bob.bait TO l2v_alice;
SET ROLE l2v_alice;
SELECT count(*) AS alice_default FROM l2v_topk(l2v_sec_q(), 3);
SET l2v.collection = 'l2v_sec_shared';
SELECT count(*) AS alice_setting FROM l2v_topk(l2v_sec_q(), 3);
RESET l2v.collection;
RESET ROLE;
REVOKE SELECT ON l2v_bob.bait FROM l2v_alice;

-- 4. a dropped table takes its registry row with it; a row left by an older version is
-- ignored by the default look-up and may be deleted by anyone
SET ROLE l2v_bob;
CREATE TABLE l2v_bob.tmp (id bigint, embedding l2v_embedding);
SELECT l2v_register_collection('l2v_bob.tmp');
DROP TABLE l2v_bob.tmp;
SELECT count(*) AS rows_of_dropped FROM l2v_collections WHERE collection::oid NOT IN (SELECT oid FROM pg_class);
CREATE TABLE l2v_bob.tmp2 (id bigint, embedding l2v_embedding);
SELECT l2v_register_collection('l2v_bob.tmp2');
RESET ROLE;
DROP SCHEMA l2v_bob CASCADE;
SELECT count(*) AS rows_of_dropped FROM l2v_collections WHERE collection::oid NOT IN (SELECT oid FROM pg_class);
SELECT array_agg(collection::text ORDER BY 1) AS registered FROM l2v_collections;
INSERT INTO l2v_collections (collection, id_column, embedding_column, model_id) VALUES (4000000000::oid::regclass, 'id', 'embedding', 'old');
SET ROLE l2v_alice;
SELECT count(*) AS alice_default FROM l2v_topk(l2v_sec_q(), 3);
SELECT l2v_unregister_collection(4000000000::oid::regclass) AS dangling_unregistered;
RESET ROLE;
SELECT count(*) AS registry_rows FROM l2v_collections;

-- 5. clear errors: a look-alike type, a view, a partitioned index, arrays of other shapes
CREATE SCHEMA l2v_sec;
GRANT USAGE ON SCHEMA l2v_sec TO l2v_alice;
CREATE DOMAIN l2v_sec.l2v_embedding AS bytea;
CREATE TABLE l2v_sec.fake (id bigint, embedding l2v_sec.l2v_embedding);
SELECT l2v_register_collection('l2v_sec.fake');
CREATE TYPE l2v_sec.pair AS (a int, b int);
CREATE TABLE l2v_sec.composite (id bigint, embedding l2v_sec.pair);
SELECT l2v_register_collection('l2v_sec.composite');
CREATE DOMAIN l2v_sec.emb AS public.l2v_embedding;
CREATE TABLE l2v_sec.domained (id bigint, embedding l2v_sec.emb);
SELECT l2v_register_collection('l2v_sec.domained');
CREATE TABLE l2v_sec.textid (id text, embedding l2v_embedding);
SELECT l2v_register_collection('l2v_sec.textid');
CREATE VIEW l2v_sec.v AS SELECT id, embedding FROM l2v_sec_shared;
SELECT l2v_register_collection('l2v_sec.v');
CREATE TABLE l2v_sec.parted (id bigint, embedding l2v_embedding) PARTITION BY RANGE (id);
CREATE TABLE l2v_sec.parted_1 PARTITION OF l2v_sec.parted FOR VALUES FROM (0) TO (100);
INSERT INTO l2v_sec.parted SELECT id, embedding FROM l2v_sec_shared;
CREATE INDEX parted_idx ON l2v_sec.parted USING l2v (embedding);
SELECT l2v_index_check('l2v_sec.parted_idx');
SELECT (l2v_index_check(inhrelid::regclass)->>'index_rows')::int AS partition_rows FROM pg_inherits WHERE inhparent = 'l2v_sec.parted_idx'::regclass;
SELECT l2v_index_check('l2v_sec_shared');
SELECT array_fill(1::real, ARRAY[4, 8])::l2v_embedding;
SELECT array_fill(1::real, ARRAY[32], ARRAY[0])::l2v_embedding;
SELECT l2v_encode(array_fill(2::real, ARRAY[2, 90]), -1.5, 0.017);
SELECT l2v_encode(array_fill(2::real, ARRAY[180], ARRAY[0]), -1.5, 0.017);
SELECT l2v_render(array_fill(2::real, ARRAY[3, 60]), -1.5, 0.017);
SELECT l2v_bitmap_pixels(array_fill(2::real, ARRAY[180], ARRAY[5]), -1.5, 0.017);
SELECT l2v_encode(array_fill(2::real, ARRAY[180], ARRAY[0]), -1.5, 0.017, 0, 10);
-- l2v_index_check needs SELECT on the table, and refuses where row-level security hides rows
SET ROLE l2v_alice;
SELECT l2v_index_check('l2v_sec.parted_1_embedding_idx');
RESET ROLE;
ALTER TABLE l2v_sec_shared ENABLE ROW LEVEL SECURITY;
CREATE POLICY few ON l2v_sec_shared FOR SELECT USING (id < 10);
SET ROLE l2v_alice;
SELECT l2v_index_check('l2v_sec_shared_idx');
RESET ROLE;
SELECT (l2v_index_check('l2v_sec_shared_idx')->>'heap_rows')::int AS owner_sees;
ALTER TABLE l2v_sec_shared DISABLE ROW LEVEL SECURITY;
DROP POLICY few ON l2v_sec_shared;

-- 6. l2v_topk reads a table directly (its l2v index's ordered scan, or every row through the
-- table access method): only with the rights of the caller's own SELECT — SELECT on the table
-- or on both columns, USAGE on its schema — and where row-level security applies to the
-- caller it reads through SQL, which applies the policies: the rows of a SELECT under them.
CREATE TABLE l2v_sec_direct (note text, id bigint, embedding l2v_embedding);
INSERT INTO l2v_sec_direct SELECT 'n', id, embedding FROM l2v_sec_shared;
SELECT l2v_register_collection('l2v_sec_direct');
SET ROLE l2v_alice;
SELECT * FROM l2v_topk(l2v_sec_q(), 3, 'l2v_sec_direct');
RESET ROLE;
GRANT SELECT (id) ON l2v_sec_direct TO l2v_alice;
SET ROLE l2v_alice;
SELECT * FROM l2v_topk(l2v_sec_q(), 3, 'l2v_sec_direct');
RESET ROLE;
GRANT SELECT (embedding) ON l2v_sec_direct TO l2v_alice;
SET ROLE l2v_alice;
SELECT count(*) AS with_both_columns FROM l2v_topk(l2v_sec_q(), 3, 'l2v_sec_direct');
SELECT l2v_last_scan_stats()->>'read' AS read;
RESET ROLE;
REVOKE SELECT (id, embedding) ON l2v_sec_direct FROM l2v_alice;
CREATE INDEX ON l2v_sec_direct USING l2v (embedding);
SET ROLE l2v_alice;
SELECT * FROM l2v_topk(l2v_sec_q(), 3, 'l2v_sec_direct');
RESET ROLE;
CREATE SCHEMA l2v_sec_closed;
CREATE TABLE l2v_sec_closed.t AS SELECT id, embedding FROM l2v_sec_shared;
GRANT SELECT ON l2v_sec_closed.t TO l2v_alice;
SELECT l2v_register_collection('l2v_sec_closed.t');
SELECT 'l2v_sec_closed.t'::regclass::oid AS closed_oid \gset
SET ROLE l2v_alice;
-- (named by OID: alice cannot look the name up in a schema she may not use)
SELECT * FROM l2v_topk(l2v_sec_q(), 3, :closed_oid::oid::regclass);
RESET ROLE;
GRANT SELECT ON l2v_sec_direct TO l2v_alice;
ALTER TABLE l2v_sec_direct ENABLE ROW LEVEL SECURITY;
CREATE POLICY few ON l2v_sec_direct FOR SELECT USING (id < 10);
CREATE FUNCTION l2v_sec_policy_check() RETURNS TABLE (read text, ids bigint[], same_as_select boolean) LANGUAGE sql AS $$
  SELECT l2v_last_scan_stats()->>'read', t.ids,
         t.ids = (SELECT array_agg(id ORDER BY l2v_similarity(embedding, l2v_sec_q()) DESC, id) FROM l2v_sec_direct)
    FROM (SELECT array_agg(id ORDER BY similarity DESC, id) AS ids FROM l2v_topk(l2v_sec_q(), 40, 'l2v_sec_direct')) t $$;
SET ROLE l2v_alice;
SELECT * FROM l2v_sec_policy_check();
RESET ROLE;
SELECT read, cardinality(ids) AS owner_sees, same_as_select FROM l2v_sec_policy_check();
DROP INDEX l2v_sec_direct_embedding_idx;
SET ROLE l2v_alice;
SELECT * FROM l2v_sec_policy_check();
RESET ROLE;
SELECT read, cardinality(ids) AS owner_sees, same_as_select FROM l2v_sec_policy_check();
DROP FUNCTION l2v_sec_policy_check();
DROP TABLE l2v_sec_direct;
DROP SCHEMA l2v_sec_closed CASCADE;

-- the trap never ran as a superuser, and bob is not one
SELECT count(*) AS trap_calls_as_superuser FROM l2v_trap_log WHERE super;
SELECT rolsuper AS bob_is_superuser FROM pg_roles WHERE rolname = 'l2v_bob';

-- DROP and CREATE EXTENSION in one backend: the cached type OID follows the new type
SELECT count(*) AS before_recreate FROM l2v_topk(l2v_sec_q(), 3, 'l2v_sec_shared');
DROP FUNCTION l2v_sec_q();
DROP SCHEMA l2v_sec CASCADE;
DROP TABLE l2v_sec_shared;
DROP EXTENSION laser2vec CASCADE;
CREATE EXTENSION laser2vec;
CREATE TABLE l2v_sec_again (id bigint, embedding l2v_embedding);
INSERT INTO l2v_sec_again SELECT i, array_fill((i / 10.0)::real, ARRAY[32]) FROM generate_series(1, 20) i;
SELECT l2v_register_collection('l2v_sec_again');
SELECT array_agg(id ORDER BY similarity DESC, id) AS after_recreate FROM l2v_topk(array_fill(1::real, ARRAY[32])::l2v_embedding, 3);
DROP TABLE l2v_sec_again;
SELECT count(*) AS registry_rows FROM l2v_collections;
DO $$ BEGIN EXECUTE format('REVOKE CREATE ON DATABASE %I FROM l2v_bob', current_database()); END $$;
DROP TABLE l2v_trap_log;
DROP ROLE l2v_bob;
DROP ROLE l2v_alice;
