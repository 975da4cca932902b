-- l2v_topk: exact top-k over a registered collection, joinable with metadata.
CREATE TABLE scans (id bigint PRIMARY KEY, log text, w float8, h float8, embedding l2v_embedding);
INSERT INTO scans
  SELECT i, 'log' || (i % 3), 2 + (i % 10) * 0.7, 2 + (i / 10) * 0.9,
         l2v_encode(test_room(2 + (i % 10) * 0.7, 2 + (i / 10) * 0.9), (-pi() / 2)::real, (pi() / 179)::real)
  FROM generate_series(1, 100) i;
INSERT INTO scans VALUES (101, 'log-null', 0, 0, NULL);  -- rows without an embedding are skipped
-- not registered yet
SELECT * FROM l2v_topk((SELECT embedding FROM scans WHERE id = 5), 10);
SELECT l2v_register_collection('scans');
SELECT collection, id_column, embedding_column, model_id = l2v_model_info()->>'model_id' AS current_model FROM l2v_collections;
-- exact: the same ids as a brute-force ORDER BY (ties broken by id)
CREATE FUNCTION topk_matches_brute_force(q l2v_embedding, k int) RETURNS boolean LANGUAGE sql AS $$
  SELECT array_agg(id ORDER BY similarity DESC, id) = (SELECT array_agg(id) FROM (
           SELECT id FROM scans WHERE embedding IS NOT NULL ORDER BY l2v_similarity(q, embedding) DESC, id LIMIT k) b)
  FROM l2v_topk(q, k)
$$;
SELECT bool_and(topk_matches_brute_force(embedding, k)) AS exact
  FROM scans, (VALUES (1), (7), (50), (200)) ks(k) WHERE id IN (3, 17, 42, 99);
SELECT count(*) AS rows_for_k_200 FROM l2v_topk((SELECT embedding FROM scans WHERE id = 5), 200);
-- the reported similarity is l2v_similarity(query, row)
SELECT bool_and(t.similarity = l2v_similarity(q.embedding, m.embedding)) AS reported_similarity
  FROM scans q, l2v_topk(q.embedding, 10) t JOIN scans m USING (id) WHERE q.id = 42;
-- results join with metadata
SELECT count(*) AS joined, bool_and(m.log LIKE 'log%') AS has_metadata
  FROM l2v_topk((SELECT embedding FROM scans WHERE id = 5), 20) t JOIN scans m USING (id);
-- a second collection in the same database
CREATE TABLE other_scans (scan_id integer, emb l2v_embedding);
INSERT INTO other_scans SELECT id + 1000, embedding FROM scans WHERE id <= 30;
SELECT l2v_register_collection('other_scans', 'scan_id', 'emb');
SELECT * FROM l2v_topk((SELECT embedding FROM scans WHERE id = 5), 5);
SELECT bool_and(id > 1000) AS from_other, count(*) FROM l2v_topk((SELECT embedding FROM scans WHERE id = 5), 5, 'other_scans');
SELECT bool_and(id <= 101) AS from_scans, count(*) FROM l2v_topk((SELECT embedding FROM scans WHERE id = 5), 5, 'scans');
SET l2v.collection = 'other_scans';
SELECT bool_and(id > 1000) AS from_guc, count(*) FROM l2v_topk((SELECT embedding FROM scans WHERE id = 5), 5);
RESET l2v.collection;
SELECT l2v_unregister_collection('other_scans') AS unregistered;
SELECT count(*) AS single_again FROM l2v_topk((SELECT embedding FROM scans WHERE id = 5), 5);
-- bad calls
SELECT * FROM l2v_topk((SELECT embedding FROM scans WHERE id = 5), 0);
SELECT * FROM l2v_topk((SELECT embedding FROM scans WHERE id = 5), -3);
SELECT * FROM l2v_topk((SELECT embedding FROM scans WHERE id = 5), 2000000000);
SELECT * FROM l2v_topk((SELECT embedding FROM scans WHERE id = 5), 5, 'other_scans');
SELECT * FROM l2v_topk((SELECT embedding FROM scans WHERE id = 5), 5, 'no_such_table');
SELECT count(*) FROM l2v_topk(NULL, 5);
SELECT l2v_register_collection('scans', 'nope');
SELECT l2v_register_collection('scans', 'log');
SELECT l2v_register_collection('scans', 'id', 'w');
-- a collection embedded with a model that is not installed is refused (10_models: with one
-- that is, it is searched with that model)
UPDATE l2v_collections SET model_id = 'another-model' WHERE collection = 'scans'::regclass;
DO $$ BEGIN
  PERFORM * FROM l2v_topk((SELECT embedding FROM scans WHERE id = 5), 5);
EXCEPTION WHEN undefined_object THEN
  RAISE NOTICE 'refused: %', SQLERRM;
END $$;
SELECT l2v_register_collection('scans');
SELECT count(*) AS after_reregister FROM l2v_topk((SELECT embedding FROM scans WHERE id = 5), 5);
-- with an l2v index, l2v_topk reads rows best first from it, with the same answers
CREATE INDEX scans_l2v ON scans USING l2v (embedding);
SELECT bool_and(topk_matches_brute_force(embedding, k)) AS exact_whatever_the_plan
  FROM scans, (VALUES (1), (7), (50), (200)) ks(k) WHERE id IN (3, 17, 42, 99);
SET enable_seqscan = off;  -- 100 rows: the planner would rather sort; show the index path
SELECT bool_and(topk_matches_brute_force(embedding, k)) AS exact_with_index
  FROM scans, (VALUES (1), (7), (50), (200)) ks(k) WHERE id IN (3, 17, 42, 99);
SELECT count(*) AS rows_k_5 FROM l2v_topk((SELECT embedding FROM scans WHERE id = 5), 5);
SELECT (l2v_last_scan_stats()->>'leaves_total')::int > 0 AS used_the_index,
       (l2v_last_scan_stats()->>'rows_returned')::int <= 100 AS stopped_early;
RESET enable_seqscan;
DROP INDEX scans_l2v;
-- every scoring kernel (l2v.kernel) gives the same exact answers, bit for bit; paths the CPU
-- lacks fall back to fp32, an unknown name is an ERROR
CREATE TABLE kernel_answers AS
  SELECT 'auto'::text AS kernel, q.id, array_agg(t.id ORDER BY t.similarity DESC, t.id) AS ids, array_agg(t.similarity ORDER BY t.similarity DESC, t.id) AS sims
    FROM scans q, l2v_topk(q.embedding, 20) t WHERE q.id IN (1, 17, 60) GROUP BY q.id;
DO $$
DECLARE k text;
BEGIN
  FOREACH k IN ARRAY ARRAY['f32-scalar', 'f32-avx2', 'f32-avx512', 'bf16-avx512', 'bf16-amx'] LOOP
    PERFORM set_config('l2v.kernel', k, false);
    INSERT INTO kernel_answers
      SELECT k, q.id, array_agg(t.id ORDER BY t.similarity DESC, t.id), array_agg(t.similarity ORDER BY t.similarity DESC, t.id)
        FROM scans q, l2v_topk(q.embedding, 20) t WHERE q.id IN (1, 17, 60) GROUP BY q.id;
  END LOOP;
END $$;
RESET l2v.kernel;
SELECT count(DISTINCT a.kernel) AS kernels, bool_and(a.ids = b.ids AND a.sims = b.sims) AS identical
  FROM kernel_answers a JOIN kernel_answers b ON b.id = a.id AND b.kernel = 'f32-scalar';
SET l2v.kernel = 'int4-abacus';
SELECT count(*) FROM l2v_topk((SELECT embedding FROM scans WHERE id = 1), 3);
RESET l2v.kernel;
DROP TABLE kernel_answers;
SELECT 'alive' AS backend;
