-- Models side by side (docs/model-bundle.md, README "Upgrading the model"): the built-in
-- model A and a second bundle B (derived by tests/models/derive_bundle.py, made by
-- scripts/regress.sh) installed under l2v.model_path. Data embedded with A keeps answering
-- with A after B becomes the session's model; nothing is silently scored with another model.
\getenv builddir PG_ABS_BUILDDIR
\set installed :builddir/bundles/installed
SELECT set_config('l2v.model_path', :'installed', false) IS NOT NULL AS set;
SELECT l2v_model_info()->>'model_id' AS a \gset
SELECT model_id AS b FROM l2v_models() WHERE source <> 'built-in' \gset
-- m_error(sql): the error sql raises, with its hint, the two model ids and the bundle
-- directory masked (they change with the shipped model and the test's directory)
CREATE FUNCTION m_error(sql text) RETURNS text LANGUAGE plpgsql AS $$
DECLARE msg text; hint text;
BEGIN
  EXECUTE sql;
  RETURN 'no error';
EXCEPTION WHEN OTHERS THEN
  GET STACKED DIAGNOSTICS msg = MESSAGE_TEXT, hint = PG_EXCEPTION_HINT;
  msg := msg || CASE WHEN hint <> '' THEN ' HINT: ' || hint ELSE '' END;
  msg := replace(replace(msg, current_setting('m.a'), '<A>'), current_setting('m.b'), '<B>');
  RETURN regexp_replace(msg, '/\S*/bundles/installed', '<installed>', 'g');
END $$;
SELECT set_config('m.a', :'a', false) IS NOT NULL AND set_config('m.b', :'b', false) IS NOT NULL AS set;
SELECT count(*) AS models, count(DISTINCT model_id) AS distinct_ids,
       bool_and(in_use = (model_id = :'a')) AS a_in_use,
       bool_and(manifest ? 'files') AS manifests
  FROM l2v_models();
-- a collection and an l2v index made under A
CREATE TABLE m_scans (id bigint PRIMARY KEY, ranges real[], embedding l2v_embedding);
INSERT INTO m_scans SELECT i, test_room(1.5 + (i % 20) * 0.3, 1.5 + (i / 20) * 0.3), NULL FROM generate_series(1, 120) i;
UPDATE m_scans SET embedding = l2v_encode(ranges, (-pi() / 2)::real, (pi() / 179)::real);
CREATE INDEX m_scans_idx ON m_scans USING l2v (embedding);
SELECT l2v_register_collection('m_scans');
SELECT model_id = :'a' AS registered_with_a FROM l2v_collections WHERE collection = 'm_scans'::regclass;
SELECT l2v_index_check('m_scans_idx')->>'model_id' = :'a' AS index_records_a;
CREATE TABLE m_before AS
  SELECT q.id AS q, array_agg(t.id ORDER BY t.similarity DESC, t.id) AS topk, array_agg(t.similarity ORDER BY t.similarity DESC, t.id) AS scores
    FROM m_scans q, l2v_topk(q.embedding, 8, 'm_scans') t WHERE q.id IN (3, 50, 117) GROUP BY q.id;
-- explicit models: the same embedding from A named or implied; B embeds differently
SELECT l2v_encode(ranges, (-pi() / 2)::real, (pi() / 179)::real, 10, model => :'a') = embedding AS a_named_equals_default,
       l2v_encode(ranges, (-pi() / 2)::real, (pi() / 179)::real, 10, model => :'b') <> embedding AS b_differs,
       l2v_similarity(embedding, embedding, :'a') = l2v_similarity(embedding, embedding) AS similarity_a,
       l2v_similarity(embedding, embedding, :'b') <> l2v_similarity(embedding, embedding) AS similarity_b_differs
  FROM m_scans WHERE id = 7;
-- B becomes the session's model
SELECT set_config('l2v.model', :'b', false) IS NOT NULL AS set;
SELECT l2v_model_info()->>'model_id' = :'b' AS info_is_b, (SELECT model_id FROM l2v_models() WHERE in_use) = :'b' AS b_in_use;
-- l2v_topk searches the A collection with A: exactly the answers of before
SELECT b.q, b.topk = t.topk AND b.scores = t.scores AS same_answers
  FROM m_before b, LATERAL (SELECT array_agg(x.id ORDER BY x.similarity DESC, x.id) AS topk, array_agg(x.similarity ORDER BY x.similarity DESC, x.id) AS scores
                              FROM l2v_topk((SELECT embedding FROM m_scans WHERE id = b.q), 8, 'm_scans') x) t ORDER BY 1;
-- scoring the A collection with B is refused before it runs, whatever the plan: ORDER BY <~>
-- (sequential or index scan) and l2v_similarity on its embedding column
SELECT m_error('SELECT id FROM m_scans ORDER BY embedding <~> (SELECT embedding FROM m_scans WHERE id = 3) LIMIT 3');
SELECT m_error('SELECT max(l2v_similarity((SELECT embedding FROM m_scans WHERE id = 3), s.embedding)) FROM m_scans s');
SELECT m_error('SELECT id FROM (SELECT id, embedding FROM m_scans) s WHERE EXISTS (SELECT 1 FROM m_scans t WHERE t.embedding <~> s.embedding < 0.5 AND t.id = s.id + 1)');
-- with the model named, or through l2v_topk, it runs
SELECT count(*) AS named_model_runs FROM m_scans WHERE l2v_similarity((SELECT embedding FROM m_scans WHERE id = 3), embedding, :'a') > 0;
-- a table that is not registered: its l2v index (built under A) refuses a scan under B
CREATE TABLE m_plain AS SELECT id, embedding FROM m_scans;
SET l2v.model = :'a';
CREATE INDEX m_plain_idx ON m_plain USING l2v (embedding);
SET l2v.model = :'b';
SET enable_seqscan = off;
SELECT m_error('SELECT id FROM m_plain ORDER BY embedding <~> (SELECT embedding FROM m_plain WHERE id = 3) LIMIT 3');
SET l2v.model = :'a';
SELECT array_agg(id) = (SELECT topk[1:3] FROM m_before WHERE q = 3) AS index_under_a
  FROM (SELECT id FROM m_scans ORDER BY embedding <~> (SELECT embedding FROM m_scans WHERE id = 3) LIMIT 3) s;
RESET enable_seqscan;
SET l2v.model = :'b';
-- an index built now records B
CREATE TABLE m_b AS SELECT id, l2v_encode(ranges, (-pi() / 2)::real, (pi() / 179)::real) AS embedding FROM m_scans;
CREATE INDEX m_b_idx ON m_b USING l2v (embedding);
SELECT l2v_index_check('m_b_idx')->>'model_id' = :'b' AS index_records_b;
SELECT bool_and(m_b.embedding = l2v_encode(m_scans.ranges, (-pi() / 2)::real, (pi() / 179)::real, 10, model => :'b')) AS session_b_equals_named_b
  FROM m_b JOIN m_scans USING (id);
-- volatility tells the truth: the session-model form is refused in an expression index and
-- a generated column; the named-model form is accepted
CREATE INDEX ON m_scans USING l2v (l2v_encode(ranges, (-pi() / 2)::real, (pi() / 179)::real));
ALTER TABLE m_scans ADD COLUMN e2 l2v_embedding GENERATED ALWAYS AS (l2v_encode(ranges, (-pi() / 2)::real, (pi() / 179)::real)) STORED;
ALTER TABLE m_scans ADD COLUMN e_a l2v_embedding GENERATED ALWAYS AS (l2v_encode(ranges, (-pi() / 2)::real, (pi() / 179)::real, 10, model => :'a')) STORED;
SELECT count(e_a) AS generated_rows FROM m_scans;
-- a model named by position after an integer range_max would be read as the window form's
-- last_beam: name it (model => ...), or write range_max as a real
SELECT l2v_encode(ranges, (-pi() / 2)::real, (pi() / 179)::real, 10.0, :'a') = embedding AS positional_real FROM m_scans WHERE id = 7;
-- unknown and NULL models
SELECT m_error($$SELECT l2v_encode(ranges, (-pi() / 2)::real, (pi() / 179)::real, 10, model => 'no-such-model') FROM m_scans WHERE id = 1$$);
SELECT l2v_encode(ranges, (-pi() / 2)::real, (pi() / 179)::real, 10, model => NULL) FROM m_scans WHERE id = 1;
SET l2v.model = 'no-such-model';
SELECT m_error('SELECT l2v_similarity(embedding, embedding) FROM m_scans WHERE id = 1');
RESET l2v.model;
-- a collection whose model is not installed: a clear ERROR naming the way out
SELECT l2v_register_collection('m_b');
UPDATE l2v_collections SET model_id = 'gone-model' WHERE collection = 'm_b'::regclass;
SELECT m_error($$SELECT * FROM l2v_topk((SELECT embedding FROM m_b WHERE id = 1), 3, 'm_b')$$);
-- only superusers choose where bundles are read from; anyone picks among installed ones
CREATE ROLE l2v_models_user;
SET ROLE l2v_models_user;
SET l2v.model_path = '/tmp';
SET l2v.model = :'a';
SELECT l2v_model_info()->>'model_id' = :'a' AS user_picks_a;
RESET ROLE;
DROP ROLE l2v_models_user;
RESET l2v.model;
RESET l2v.model_path;
DROP TABLE m_scans, m_before, m_b, m_plain;
DROP FUNCTION m_error(text);
