-- SQL as people, BI tools and drivers write it (issue 14). Each friction is the call that
-- failed before 0.4.0 (its error quoted in the comment above it), now answering; then bad
-- input. Model-dependent numbers are not printed.

-- 1. double precision arguments: pi(), radians(), a driver's floats and lists
-- was: ERROR:  function l2v_encode(real[], double precision, double precision) does not exist
SELECT l2v_encode(test_room(4, 3), -pi() / 2, pi() / 179) IS NOT NULL AS encoded;
SELECT l2v_encode(test_room(4, 3), radians(-90), radians(180.0 / 179), 10) IS NOT NULL AS encoded_radians;
SELECT l2v_encode(test_room(4, 3), -pi() / 2, pi() / 179, 10, 170) IS NOT NULL AS encoded_window;
SELECT l2v_encode(test_room(4, 3), -pi() / 2, pi() / 179, 10, model => (SELECT model_id FROM l2v_models() WHERE in_use)) IS NOT NULL AS encoded_named_model;
-- was: ERROR:  function l2v_render(real[], double precision, double precision) does not exist
SELECT substr(l2v_render(test_room(4, 3), -pi() / 2, pi() / 179), 2, 3) AS png;
-- was: ERROR:  function l2v_bitmap_pixels(real[], double precision, double precision) does not exist
SELECT l2v_bitmap_pixels(test_room(4, 3), -pi() / 2, pi() / 179) > 0 AS has_pixels;
-- psycopg 3 sends Python floats as float8 and lists of them as float8[]
-- was: ERROR:  function l2v_encode(double precision[], double precision, double precision) does not exist
PREPARE from_driver(float8[], float8, float8) AS SELECT l2v_encode($1, $2, $3) IS NOT NULL AS encoded_from_driver;
EXECUTE from_driver(test_room(4, 3)::float8[], -1.5707963267948966, 0.017551608191456);
-- one implementation: float8 values that are float4 values give the very same embedding
SELECT l2v_encode(test_room(4, 3)::float8[], (-pi() / 2)::real::float8, (pi() / 179)::real::float8)
     = l2v_encode(test_room(4, 3), (-pi() / 2)::real, (pi() / 179)::real) AS same_embedding,
       l2v_bitmap_pixels(test_room(4, 3)::float8[], (-pi() / 2)::real::float8, (pi() / 179)::real::float8)
     = l2v_bitmap_pixels(test_room(4, 3), (-pi() / 2)::real, (pi() / 179)::real) AS same_bitmap;
-- the real forms still resolve as before, numeric literals too (no ambiguity)
SELECT l2v_encode(test_room(4, 3), -1.5708, 0.01755) IS NOT NULL AS numeric_literals,
       l2v_encode(test_room(4, 3), (-pi() / 2)::real, (pi() / 179)::real) IS NOT NULL AS real_args;
-- bad input: clear errors
SELECT l2v_encode(test_room(4, 3)::float8[], NULL::float8, pi() / 179);
SELECT l2v_encode(test_room(4, 3), -pi() / 2, 'infinity'::float8);
SELECT l2v_encode(array_fill(2::float8, ARRAY[2, 90]), -pi() / 2, pi() / 179);
SELECT l2v_encode(NULL::float8[], -pi() / 2, pi() / 179);
SELECT l2v_encode(test_room(4, 3), -pi() / 2, pi() / 179, 10, 500);

-- 2. casts from double precision[], numeric[], integer[]
CREATE TABLE f_emb (id bigint, embedding l2v_embedding);
-- was: ERROR:  column "embedding" is of type l2v_embedding but expression is of type double precision[]
PREPARE insert_list(bigint, float8[]) AS INSERT INTO f_emb VALUES ($1, $2);
EXECUTE insert_list(1, array_fill(0.25::float8, ARRAY[32]));
-- was: ERROR:  cannot cast type numeric[] to l2v_embedding
INSERT INTO f_emb VALUES (2, (SELECT array_agg(i / 10.0 ORDER BY i) FROM generate_series(1, 32) i));
-- was: ERROR:  cannot cast type integer[] to l2v_embedding
INSERT INTO f_emb VALUES (3, array_fill(1, ARRAY[32]));
SELECT array_fill(0.5::float8, ARRAY[32])::l2v_embedding = array_fill(0.5::real, ARRAY[32])::l2v_embedding AS float8_cast,
       array_fill(0.5::numeric, ARRAY[32])::l2v_embedding = array_fill(0.5::real, ARRAY[32])::l2v_embedding AS numeric_cast,
       array_fill(3, ARRAY[32])::l2v_embedding = array_fill(3::real, ARRAY[32])::l2v_embedding AS integer_cast;
SELECT id, embedding FROM f_emb ORDER BY id;
-- bad input
SELECT array_fill(0.5::float8, ARRAY[31])::l2v_embedding;
SELECT ARRAY[1, NULL, 3]::float8[]::l2v_embedding;
SELECT array_fill(1e300::float8, ARRAY[32])::l2v_embedding;
SELECT array_fill('NaN'::numeric, ARRAY[32])::l2v_embedding;
SELECT array_fill(1e400::numeric, ARRAY[32])::l2v_embedding;
SELECT array_fill(1, ARRAY[4, 8])::l2v_embedding;

-- 3. equality and order: DISTINCT, GROUP BY, count(DISTINCT), ORDER BY, UNIQUE, hash
INSERT INTO f_emb SELECT 10 + i, embedding FROM f_emb, generate_series(1, 3) i;
INSERT INTO f_emb VALUES (20, array_fill(0::real, ARRAY[32])), (21, array_fill('-0'::real, ARRAY[32]));
-- was: ERROR:  could not identify an equality operator for type l2v_embedding
SELECT count(DISTINCT embedding) AS distinct_embeddings FROM f_emb;
SELECT count(*) AS distinct_rows FROM (SELECT DISTINCT embedding FROM f_emb) s;
SELECT count(*) AS copies, min(id) AS first FROM f_emb GROUP BY embedding ORDER BY 2;
SET enable_hashagg = off;  -- the same by sorting (btree order) instead of hashing
SELECT count(*) AS copies, min(id) AS first FROM f_emb GROUP BY embedding ORDER BY 2;
EXPLAIN (COSTS OFF) SELECT DISTINCT embedding FROM f_emb;
RESET enable_hashagg;
SET enable_sort = off;
EXPLAIN (COSTS OFF) SELECT embedding, count(*) FROM f_emb GROUP BY embedding;
RESET enable_sort;
-- -0 = 0, and they hash alike
SELECT l2v_embedding_hash(array_fill('-0'::real, ARRAY[32])::l2v_embedding) = l2v_embedding_hash(array_fill(0::real, ARRAY[32])::l2v_embedding) AS same_hash;
SELECT array_agg(id ORDER BY embedding, id) AS by_embedding FROM f_emb;
SELECT array_fill(1::real, ARRAY[32])::l2v_embedding < array_fill(2::real, ARRAY[32])::l2v_embedding AS lt,
       array_fill(1::real, ARRAY[32])::l2v_embedding >= array_fill(1::real, ARRAY[32])::l2v_embedding AS ge;
CREATE UNIQUE INDEX f_emb_unique ON f_emb (embedding);
DELETE FROM f_emb WHERE id > 3;
CREATE UNIQUE INDEX f_emb_unique ON f_emb (embedding);
INSERT INTO f_emb VALUES (4, array_fill(1, ARRAY[32]));
CREATE INDEX f_emb_hash ON f_emb USING hash (embedding);
SET enable_seqscan = off;
SELECT id FROM f_emb WHERE embedding = array_fill(0.25::real, ARRAY[32])::l2v_embedding;
RESET enable_seqscan;
-- joins on embeddings (0.5.0): = HASHES and MERGES, so the planner may hash- or merge-join
-- on it, with the nested loop's answer (-0 joins 0). Was (0.4.0): only a nested loop, even
-- with enable_nestloop off ("Nested Loop" in both plans below, f and f in the first row)
SELECT oprcanhash, oprcanmerge FROM pg_operator WHERE oid = '=(l2v_embedding,l2v_embedding)'::regoperator;
CREATE TABLE f_emb2 (id bigint, embedding l2v_embedding);
INSERT INTO f_emb2 SELECT id + 100, embedding FROM f_emb;
INSERT INTO f_emb2 SELECT id + 200, embedding FROM f_emb WHERE id > 1;
INSERT INTO f_emb VALUES (5, array_fill(0::real, ARRAY[32]));
INSERT INTO f_emb2 VALUES (305, array_fill('-0'::real, ARRAY[32])), (306, array_fill(7::real, ARRAY[32]));
SET enable_hashjoin = off;
SET enable_mergejoin = off;
SELECT a.id, b.id AS match FROM f_emb a JOIN f_emb2 b ON a.embedding = b.embedding ORDER BY 1, 2;
RESET enable_hashjoin;
SET enable_nestloop = off;
EXPLAIN (COSTS OFF) SELECT a.id, b.id AS match FROM f_emb a JOIN f_emb2 b ON a.embedding = b.embedding;
SELECT a.id, b.id AS match FROM f_emb a JOIN f_emb2 b ON a.embedding = b.embedding ORDER BY 1, 2;
SET enable_hashjoin = off;
SET enable_mergejoin = on;
EXPLAIN (COSTS OFF) SELECT a.id, b.id AS match FROM f_emb a JOIN f_emb2 b ON a.embedding = b.embedding;
SELECT a.id, b.id AS match FROM f_emb a JOIN f_emb2 b ON a.embedding = b.embedding ORDER BY 1, 2;
RESET enable_hashjoin;
RESET enable_mergejoin;
RESET enable_nestloop;
DROP TABLE f_emb2;
DROP TABLE f_emb;

-- 4. a spelling of ORDER BY embedding <~> q that BI tools' SQL parsers accept: <=>
-- (Superset: HTTP 422 "Error parsing near '>'" for <~>; tests/integration/test_readme_sql.py)
CREATE TABLE f_idx (id bigint PRIMARY KEY, embedding l2v_embedding);
INSERT INTO f_idx SELECT i, l2v_encode(test_room(1.5 + (i % 20) * 0.3, 1.5 + (i / 20) * 0.3), -pi() / 2, pi() / 179)
  FROM generate_series(1, 200) i;
CREATE INDEX f_idx_l2v ON f_idx USING l2v (embedding);
SET enable_seqscan = off;
EXPLAIN (COSTS OFF) SELECT id FROM f_idx ORDER BY embedding <=> (SELECT embedding FROM f_idx WHERE id = 42) LIMIT 10;
SELECT (SELECT array_agg(id) FROM (SELECT id FROM f_idx ORDER BY embedding <=> (SELECT embedding FROM f_idx WHERE id = 42) LIMIT 10) a)
     = (SELECT array_agg(id) FROM (SELECT id FROM f_idx ORDER BY embedding <~> (SELECT embedding FROM f_idx WHERE id = 42) LIMIT 10) b)
       AS same_answer_as_tilde;
SELECT (l2v_last_scan_stats()->>'leaves_total')::int > 0 AS used_the_index;
RESET enable_seqscan;
DROP TABLE f_idx;

-- 5. every function, operator, type, cast and operator class has a comment; every setting
-- a short and a long description
SELECT d.classid::regclass AS catalog, pg_describe_object(d.classid, d.objid, d.objsubid) AS uncommented
  FROM pg_depend d JOIN pg_extension e ON e.oid = d.refobjid
 WHERE d.refclassid = 'pg_extension'::regclass AND e.extname = 'laser2vec' AND d.deptype = 'e'
   AND d.classid IN ('pg_proc'::regclass, 'pg_operator'::regclass, 'pg_type'::regclass, 'pg_cast'::regclass,
                     'pg_opclass'::regclass, 'pg_am'::regclass, 'pg_event_trigger'::regclass, 'pg_class'::regclass)
   AND obj_description(d.objid, d.classid::regclass::text) IS NULL
   AND NOT (d.classid = 'pg_type'::regclass AND d.objid = 'l2v_embedding[]'::regtype)
   AND NOT (d.classid = 'pg_class'::regclass AND d.objid <> 'l2v_collections'::regclass)
 ORDER BY 1, 2;
SELECT count(*) AS l2v_settings, count(*) FILTER (WHERE short_desc <> '' AND coalesce(extra_desc, '') <> '') AS described
  FROM pg_settings WHERE name LIKE 'l2v.%';

-- 6. episodes: the best scan of each distinct pass, not five frames of one
-- A robot passes the same room three times: log a at t = 0..4 s and 100..104 s, log b at
-- t = 50..54 s (one frame a second, the room a little different each time); other rooms
-- between.
CREATE TABLE f_scans (id bigint PRIMARY KEY, log text, seq int, stamp float8, at timestamptz, pass text, embedding l2v_embedding);
INSERT INTO f_scans
  SELECT row_number() OVER (ORDER BY l, t), l, t, t, to_timestamp(1800000000 + t), CASE WHEN p THEN l || ':' || t / 50 END,
         l2v_encode(test_room(CASE WHEN p THEN 4 + (t % 50) * 0.03 ELSE 6 + (t % 7) * 0.5 END, CASE WHEN p THEN 3 ELSE 1.6 END), -pi() / 2, pi() / 179)
    FROM (SELECT 'a' AS l, t, (t % 100) < 5 AS p FROM generate_series(0, 104) t
          UNION ALL SELECT 'b', t, t BETWEEN 50 AND 54 FROM generate_series(30, 74) t) s;
SELECT pass, count(*) AS frames FROM f_scans GROUP BY 1 ORDER BY 1;
SELECT l2v_register_collection('f_scans');
CREATE FUNCTION f_q() RETURNS l2v_embedding LANGUAGE sql AS $$ SELECT embedding FROM f_scans WHERE log = 'a' AND seq = 2 $$;
-- frames: l2v_topk's top 10 holds several frames of each pass
SELECT count(*) AS frames, count(DISTINCT s.pass) AS passes FROM l2v_topk(f_q(), 10, 'f_scans') t JOIN f_scans s USING (id);
-- passes: one row per pass, joinable like l2v_topk
SELECT s.pass FROM l2v_topk_episodes(f_q(), 3, 'f_scans') e JOIN f_scans s USING (id) ORDER BY 1;
-- each is the best scan of its pass, best first: the same as grouping the full ranking
SELECT (SELECT array_agg(id ORDER BY similarity DESC, id) FROM l2v_topk_episodes(f_q(), 3, 'f_scans'))
     = (SELECT array_agg(id ORDER BY sim DESC, id) FROM (
          SELECT DISTINCT ON (s.pass) s.id, l2v_similarity(f_q(), s.embedding) AS sim FROM f_scans s
           WHERE s.pass IS NOT NULL ORDER BY s.pass, 2 DESC, s.id) b) AS best_of_each_pass;
SELECT bool_and(e.similarity = t.similarity) AS similarity_as_topk
  FROM l2v_topk_episodes(f_q(), 3, 'f_scans') e JOIN l2v_topk(f_q(), 300, 'f_scans') t USING (id);
-- more passes than the top frames hold: the ranking is widened until k passes are found
-- (no two scans returned of one log are within the gap of each other)
CREATE TEMP TABLE f_e30 AS SELECT s.* FROM l2v_topk_episodes(f_q(), 30, 'f_scans') e JOIN f_scans s USING (id);
SELECT count(*) > 3 AS more_than_the_rooms, count(*) = count(DISTINCT id) AS distinct_scans,
       (SELECT count(*) FROM f_e30 x JOIN f_e30 y ON x.id < y.id AND x.log = y.log AND abs(x.stamp - y.stamp) <= 10) AS within_gap
  FROM f_e30;
DROP TABLE f_e30;
-- the gap: 0 = every frame its own pass (= l2v_topk); huge = one pass per log;
-- log_column => NULL = the collection is one log
SELECT (SELECT array_agg(id ORDER BY similarity DESC, id) FROM l2v_topk_episodes(f_q(), 10, 'f_scans', gap => 0))
     = (SELECT array_agg(id ORDER BY similarity DESC, id) FROM l2v_topk(f_q(), 10, 'f_scans')) AS gap_0_is_topk;
SELECT s.log FROM l2v_topk_episodes(f_q(), 5, 'f_scans', gap => 1e6) e JOIN f_scans s USING (id) ORDER BY 1;
SELECT count(*) AS one_log FROM l2v_topk_episodes(f_q(), 5, 'f_scans', gap => 1e6, log_column => NULL);
-- the time may be a timestamp (gap in seconds) or a sequence number (gap in its units)
SELECT (SELECT array_agg(id) FROM l2v_topk_episodes(f_q(), 3, 'f_scans', time_column => 'at'))
     = (SELECT array_agg(id) FROM l2v_topk_episodes(f_q(), 3, 'f_scans')) AS timestamptz_time,
       (SELECT array_agg(id) FROM l2v_topk_episodes(f_q(), 3, 'f_scans', gap => 10, time_column => 'seq'))
     = (SELECT array_agg(id) FROM l2v_topk_episodes(f_q(), 3, 'f_scans')) AS integer_time;
-- the default collection and the setting, as for l2v_topk
SET l2v.collection = 'f_scans';
SELECT count(*) AS from_setting FROM l2v_topk_episodes(f_q(), 3);
RESET l2v.collection;
-- bad input: wrong gap, NULLs, a collection without the time or log column
SELECT * FROM l2v_topk_episodes(f_q(), 3, 'f_scans', gap => -1);
SELECT * FROM l2v_topk_episodes(f_q(), 3, 'f_scans', gap => 'NaN');
SELECT * FROM l2v_topk_episodes(f_q(), 3, 'f_scans', gap => 'infinity');
SELECT * FROM l2v_topk_episodes(f_q(), 3, 'f_scans', gap => NULL);
SELECT * FROM l2v_topk_episodes(NULL, 3, 'f_scans');
SELECT * FROM l2v_topk_episodes(f_q(), NULL, 'f_scans');
SELECT * FROM l2v_topk_episodes(f_q(), 0, 'f_scans');
SELECT * FROM l2v_topk_episodes(f_q(), 3, 'f_scans', time_column => NULL);
SELECT * FROM l2v_topk_episodes(f_q(), 3, 'f_scans', time_column => 'when');
SELECT * FROM l2v_topk_episodes(f_q(), 3, 'f_scans', time_column => 'log');
SELECT * FROM l2v_topk_episodes(f_q(), 3, 'f_scans', log_column => 'robot');
CREATE TABLE f_no_time (id bigint, log text, embedding l2v_embedding);
INSERT INTO f_no_time SELECT id, log, embedding FROM f_scans;
SELECT l2v_register_collection('f_no_time');
SELECT * FROM l2v_topk_episodes(f_q(), 3, 'f_no_time');
SELECT * FROM l2v_topk_episodes(f_q(), 3, 'f_unregistered');
DROP TABLE f_no_time;
DROP FUNCTION f_q();
DROP TABLE f_scans;
SELECT 'alive' AS backend;
