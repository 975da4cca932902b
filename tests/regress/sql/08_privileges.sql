-- Privileges: a role without superuser cannot point the server at files (l2v.model_dir,
-- l2v.onnxruntime_library: SET, SET LOCAL, set_config, ALTER ROLE) or size its processes'
-- memory (l2v.malloc_keep_mb), and can use everything
-- else: the type, encoding, similarity, an l2v index, a collection of its own, l2v_topk.
-- It cannot change other roles' registrations and reads tables only with its own rights.
-- docs/privileges.md lists every object and what it needs.
CREATE ROLE l2v_priv_user LOGIN;
CREATE SCHEMA l2v_priv AUTHORIZATION l2v_priv_user;
CREATE TABLE l2v_priv_owned (id bigint, embedding l2v_embedding);  -- owned by the superuser
INSERT INTO l2v_priv_owned SELECT i, array_fill((i / 10.0)::real, ARRAY[32]) FROM generate_series(1, 20) i;
SELECT l2v_register_collection('l2v_priv_owned');
SET ROLE l2v_priv_user;
SELECT rolsuper FROM pg_roles WHERE rolname = current_user;
-- the path settings are refused however they are set
SET l2v.model_dir = '/tmp';
BEGIN; SET LOCAL l2v.onnxruntime_library = '/tmp/libevil.so'; ROLLBACK;
SELECT set_config('l2v.model_dir', '/etc', false);
BEGIN; SELECT set_config('l2v.onnxruntime_library', '/tmp/libevil.so', true); ROLLBACK;
ALTER ROLE l2v_priv_user SET l2v.model_dir = '/tmp';
SHOW l2v.model_dir;
-- and so is the memory a backend keeps (l2v.malloc_keep_mb: it sizes the server's processes)
SET l2v.malloc_keep_mb = 1024;
-- the other settings are the user's own
SET l2v.max_evaluations = 10;
RESET l2v.max_evaluations;
-- normal use, in the user's own schema
SET search_path = l2v_priv, public;
CREATE TABLE scans (id bigint, embedding l2v_embedding);
INSERT INTO scans SELECT i, l2v_encode(test_room(2 + i * 0.1, 3), (-pi() / 2)::real, (pi() / 179)::real) FROM generate_series(1, 50) i;
CREATE INDEX ON scans USING l2v (embedding);
SELECT l2v_register_collection('l2v_priv.scans');
SET l2v.collection = 'l2v_priv.scans';
SELECT count(*) AS topk_rows FROM l2v_topk((SELECT embedding FROM scans WHERE id = 7), 5);
SELECT count(*) AS knn_rows FROM (SELECT id FROM scans ORDER BY embedding <~> (SELECT embedding FROM scans WHERE id = 7) LIMIT 5) s;
SELECT l2v_last_scan_stats() IS NOT NULL AS has_stats,
       l2v_model_info() ? 'model_id' AS model_info,
       length(l2v_render(test_room(4, 3), -1.5, 0.017)) > 0 AS renders,
       l2v_similarity(embedding, embedding) > 0 AS scores
  FROM scans WHERE id = 1;
-- another role's table: no registering or unregistering it, no rows of the registry to
-- change, and l2v_topk reads it with the caller's rights only
SELECT l2v_register_collection('public.l2v_priv_owned');
SELECT l2v_unregister_collection('public.l2v_priv_owned') AS unregistered;
UPDATE l2v_collections SET model_id = 'forged' WHERE collection = 'public.l2v_priv_owned'::regclass;
DELETE FROM l2v_collections WHERE collection = 'public.l2v_priv_owned'::regclass;
SELECT count(*) AS rows_of_others_visible FROM l2v_collections WHERE collection = 'public.l2v_priv_owned'::regclass;
SELECT * FROM l2v_topk(array_fill(0::real, ARRAY[32])::l2v_embedding, 3, 'public.l2v_priv_owned');
RESET l2v.collection;
RESET search_path;
RESET ROLE;
SELECT model_id <> 'forged' AS registry_unchanged FROM l2v_collections WHERE collection = 'l2v_priv_owned'::regclass;
-- the only SECURITY DEFINER function is the event trigger that forgets dropped tables (it
-- cannot be called directly, nor by PUBLIC); the plpgsql ones pin search_path
SELECT p.proname AS security_definer, p.prorettype::regtype, p.proacl FROM pg_proc p JOIN pg_depend d ON d.objid = p.oid AND d.deptype = 'e'
  JOIN pg_extension e ON e.oid = d.refobjid WHERE e.extname = 'laser2vec' AND p.prosecdef;
SELECT p.proname, p.proconfig FROM pg_proc p JOIN pg_depend d ON d.objid = p.oid AND d.deptype = 'e'
  JOIN pg_extension e ON e.oid = d.refobjid WHERE e.extname = 'laser2vec' AND p.prolang = (SELECT oid FROM pg_language WHERE lanname = 'plpgsql')
 ORDER BY 1;
SELECT l2v_unregister_collection('l2v_priv.scans') AND l2v_unregister_collection('l2v_priv_owned') AS cleaned;
DROP SCHEMA l2v_priv CASCADE;
DROP TABLE l2v_priv_owned;
DROP ROLE l2v_priv_user;
SELECT 1 AS alive;
