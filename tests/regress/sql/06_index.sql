-- The l2v index access method: exact ORDER BY embedding <~> q through the index.
-- Model-dependent numbers are not printed; every check is a boolean or a count.
CREATE TABLE iscans (id bigint PRIMARY KEY, grp int, embedding l2v_embedding);
INSERT INTO iscans
  SELECT i, i % 5, l2v_encode(test_room(1.5 + (i % 30) * 0.25, 1.5 + (i / 30) * 0.25), (-pi() / 2)::real, (pi() / 179)::real)
  FROM generate_series(1, 600) i;
INSERT INTO iscans VALUES (0, 0, NULL);  -- NULL embeddings are not indexed
CREATE INDEX iscans_l2v ON iscans USING l2v (embedding) WITH (leaf_size = 16);
SELECT amname FROM pg_am a JOIN pg_class c ON c.relam = a.oid WHERE c.relname = 'iscans_l2v';
-- queries: rows of the table and rooms that are not in it
CREATE TABLE iqueries (qid int, q l2v_embedding);
INSERT INTO iqueries SELECT id, embedding FROM iscans WHERE id IN (1, 77, 150, 299, 451, 600);
INSERT INTO iqueries SELECT 1000 + i, l2v_encode(test_room(2.1 + i * 0.9, 7.3 - i * 0.8), (-pi() / 2)::real, (pi() / 179)::real)
  FROM generate_series(1, 4) i;
-- the index order is chosen by cost for ORDER BY <~> LIMIT k
EXPLAIN (COSTS OFF) SELECT id FROM iscans ORDER BY embedding <~> (SELECT q FROM iqueries WHERE qid = 1) LIMIT 10;
-- and with a filter on top
SET enable_seqscan = off;
EXPLAIN (COSTS OFF) SELECT id FROM iscans WHERE grp = 2 ORDER BY embedding <~> (SELECT q FROM iqueries WHERE qid = 1) LIMIT 10;
-- exact: the index returns the same rows in the same order as a brute-force sort by
-- similarity (ties by ctid, as the index breaks them by TID)
CREATE FUNCTION index_matches_brute_force(tbl regclass, q l2v_embedding, k int, g int DEFAULT NULL) RETURNS boolean
LANGUAGE plpgsql AS $$
DECLARE via_index bigint[]; brute bigint[]; filt text := CASE WHEN g IS NULL THEN '' ELSE format('AND grp = %s', g) END;
BEGIN
  EXECUTE format('SELECT array_agg(id) FROM (SELECT id FROM %s WHERE true %s ORDER BY embedding <~> $1 LIMIT $2) s', tbl, filt)
    INTO via_index USING q, k;
  EXECUTE format('SELECT array_agg(id) FROM (SELECT id FROM %s WHERE embedding IS NOT NULL %s ORDER BY l2v_similarity($1, embedding) DESC, ctid LIMIT $2) s', tbl, filt)
    INTO brute USING q, k;
  RETURN via_index IS NOT DISTINCT FROM brute;
END $$;
-- the function's query runs as an index scan
CREATE FUNCTION plan_of(tbl regclass, q l2v_embedding) RETURNS SETOF text LANGUAGE plpgsql AS $$
BEGIN RETURN QUERY EXECUTE format('EXPLAIN (COSTS OFF) SELECT id FROM %s WHERE true ORDER BY embedding <~> %L::l2v_embedding LIMIT 5', tbl, q); END $$;
SELECT count(*) > 0 AS uses_index FROM plan_of('iscans', (SELECT q FROM iqueries WHERE qid = 1)) p WHERE p LIKE '%Index Scan using iscans_l2v%';
CREATE VIEW ks(k) AS VALUES (1), (5), (16), (17), (100), (599), (2000);
SELECT count(*) AS checks, bool_and(index_matches_brute_force('iscans', q, k)) AS exact FROM iqueries, ks;
SELECT count(*) AS checks, bool_and(index_matches_brute_force('iscans', q, k, g)) AS exact_filtered
  FROM iqueries, (VALUES (1), (10), (50)) ks(k), generate_series(0, 4) g;
-- the distances an index scan's ORDER BY projects (the scan hands over the score it returned
-- with each row instead of scoring the row again) are 1 - l2v_similarity computed afresh,
-- bit for bit, exact and anytime
CREATE FUNCTION index_distances_match(q l2v_embedding, k int, budget int) RETURNS boolean LANGUAGE plpgsql AS $$
DECLARE got real[]; ids bigint[]; fresh real[];
BEGIN
  PERFORM set_config('l2v.max_evaluations', budget::text, true);
  SELECT array_agg(d ORDER BY rn), array_agg(id ORDER BY rn) INTO got, ids
    FROM (SELECT id, embedding <~> q AS d, row_number() OVER () AS rn FROM (SELECT id, embedding FROM iscans ORDER BY embedding <~> q LIMIT k) s) t;
  SELECT array_agg(1 - l2v_similarity(q, i.embedding) ORDER BY u.o) INTO fresh
    FROM unnest(ids) WITH ORDINALITY u(id, o) JOIN iscans i ON i.id = u.id;
  PERFORM set_config('l2v.max_evaluations', '0', true);
  RETURN got = fresh AND cardinality(got) = k;
END $$;
SELECT count(*) AS checks, bool_and(index_distances_match(q, k, b)) AS same_distances
  FROM iqueries, (VALUES (1), (20), (200)) ks(k), (VALUES (0), (50)) bs(b);
-- a full index scan returns every non-NULL row once, in non-increasing similarity
SELECT count(*) AS rows, count(DISTINCT id) AS distinct_rows, bool_and(prev IS NULL OR sim <= prev) AS non_increasing
  FROM (SELECT id, sim, lag(sim) OVER (ORDER BY rn) AS prev
        FROM (SELECT id, l2v_similarity(qq.q, embedding) AS sim, row_number() OVER () AS rn
              FROM (SELECT id, embedding FROM iscans ORDER BY embedding <~> (SELECT q FROM iqueries WHERE qid = 1001) LIMIT 100000) s,
                   (SELECT q FROM iqueries WHERE qid = 1001) qq) t) u;
-- scan statistics: every leaf visited or pruned, rows scored no more than rows indexed
SELECT id IS NOT NULL AS got_row FROM iscans ORDER BY embedding <~> (SELECT q FROM iqueries WHERE qid = 77) LIMIT 1;
SELECT (s->>'leaves_visited')::int + (s->>'leaves_pruned')::int = (s->>'leaves_total')::int AS leaves_add_up,
       (s->>'leaves_total')::int = 600 / 16 + 1 AS leaves_of_16,
       (s->>'rows_scored')::int BETWEEN 1 AND 600 AS rows_scored_ok, (s->>'rows_returned')::int AS returned,
       (s->>'exact')::boolean AS exact
  FROM l2v_last_scan_stats() s;
-- Algorithm 1 ran: leaves were sampled at random; every leaf was sampled, expanded through
-- the ε-graph, scored while emitting, or pruned
SELECT (s->>'leaves_sampled')::int > 0 AS sampled,
       (s->>'leaves_sampled')::int + (s->>'leaves_expanded')::int + (s->>'leaves_emission')::int = (s->>'leaves_visited')::int AS phases_add_up
  FROM l2v_last_scan_stats() s;
-- the structure check: every live heap row reachable, pages and graph refs well formed
CREATE FUNCTION index_ok(idx regclass) RETURNS TABLE (rows_match boolean, missing bigint, has_edges boolean) LANGUAGE sql AS $$
  SELECT (c->>'index_rows')::bigint >= (c->>'heap_rows')::bigint, (c->>'heap_rows_missing')::bigint, (c->>'edges')::bigint > 0
  FROM l2v_index_check(idx) c $$;
SELECT * FROM index_ok('iscans_l2v');
-- exact for any k of Algorithm 1 and any sampling period (they order the work only)
CREATE VIEW ks_small(k) AS VALUES (1), (17), (100);
SET l2v.search_k = 1;
SELECT count(*) AS checks, bool_and(index_matches_brute_force('iscans', q, k)) AS exact_search_k_1 FROM iqueries, ks_small;
SET l2v.search_k = 5000;
SET l2v.sampling_period = 1;
SELECT count(*) AS checks, bool_and(index_matches_brute_force('iscans', q, k)) AS exact_search_k_5000_t_1 FROM iqueries, ks_small;
SET l2v.sampling_period = 100000;
SELECT count(*) AS checks, bool_and(index_matches_brute_force('iscans', q, k, 2)) AS exact_t_all_filtered FROM iqueries, ks_small;
RESET l2v.search_k;
RESET l2v.sampling_period;
-- l2v_topk reads through the index (with its own k) and equals the brute-force top k
SELECT l2v_register_collection('iscans');
SELECT count(*) AS checks, bool_and(via_topk IS NOT DISTINCT FROM brute) AS topk_exact
  FROM iqueries, ks_small,
       LATERAL (SELECT array_agg(id ORDER BY similarity DESC, id) AS via_topk FROM l2v_topk(q, k, 'iscans')) a,
       LATERAL (SELECT array_agg(id ORDER BY sim DESC, id) AS brute FROM
                  (SELECT id, l2v_similarity(q, embedding) AS sim FROM iscans WHERE embedding IS NOT NULL
                    ORDER BY l2v_similarity(q, embedding) DESC, id LIMIT k) s) b;
SELECT l2v_unregister_collection('iscans');
-- inserts after the build (new leaves, widened boxes)
INSERT INTO iscans
  SELECT i, i % 5, l2v_encode(test_room(1.6 + (i % 17) * 0.33, 1.4 + (i % 23) * 0.29), (-pi() / 2)::real, (pi() / 179)::real)
  FROM generate_series(601, 800) i;
INSERT INTO iscans SELECT 800 + id, grp, embedding FROM iscans WHERE id BETWEEN 1 AND 20;  -- duplicates: exact ties
SELECT count(*) AS checks, bool_and(index_matches_brute_force('iscans', q, k)) AS exact_after_insert FROM iqueries, ks;
SELECT count(*) AS checks, bool_and(index_matches_brute_force('iscans', q, k, 3)) AS exact_filtered_after_insert
  FROM iqueries, (VALUES (1), (7), (60)) ks(k);
SELECT * FROM index_ok('iscans_l2v');
-- DELETE + VACUUM removes the dead rows from the index
DELETE FROM iscans WHERE id % 7 = 0 OR id BETWEEN 300 AND 340;
VACUUM iscans;
SELECT count(*) AS index_rows FROM (SELECT id FROM iscans ORDER BY embedding <~> (SELECT q FROM iqueries WHERE qid = 1) LIMIT 100000) s;
SELECT (l2v_last_scan_stats()->>'rows_returned')::int = (SELECT count(*) FROM iscans WHERE embedding IS NOT NULL) AS dead_rows_gone;
SELECT count(*) AS checks, bool_and(index_matches_brute_force('iscans', q, k)) AS exact_after_vacuum FROM iqueries, ks;
SELECT * FROM index_ok('iscans_l2v');
-- new rows reuse the freed heap space; still exact
INSERT INTO iscans SELECT 2000 + row_number() OVER (), i % 5, q FROM iqueries, generate_series(1, 3) i;
SELECT count(*) AS checks, bool_and(index_matches_brute_force('iscans', q, k)) AS exact_after_reuse FROM iqueries, ks;
SELECT * FROM index_ok('iscans_l2v');
REINDEX INDEX iscans_l2v;
SELECT * FROM index_ok('iscans_l2v');
SELECT count(*) AS checks, bool_and(index_matches_brute_force('iscans', q, k)) AS exact_after_reindex FROM iqueries, ks;
SELECT count(*) AS checks, bool_and(index_matches_brute_force('iscans', q, k, g)) AS exact_filtered_after_reindex
  FROM iqueries, (VALUES (3), (30)) ks(k), generate_series(0, 4) g;
-- a second indexed table in the same database (default leaf_size), queried together
CREATE TABLE iscans2 (id bigint, grp int, embedding l2v_embedding);
INSERT INTO iscans2 SELECT 10000 + id, grp, embedding FROM iscans WHERE id % 3 = 0;
CREATE INDEX ON iscans2 USING l2v (embedding);
SELECT count(*) AS checks, bool_and(index_matches_brute_force('iscans2', q, k)) AS exact_second_table FROM iqueries, ks;
SELECT (SELECT count(*) FROM (SELECT id FROM iscans ORDER BY embedding <~> q.q LIMIT 3) a WHERE id < 10000) AS from_first,
       (SELECT count(*) FROM (SELECT id FROM iscans2 ORDER BY embedding <~> q.q LIMIT 3) b WHERE id >= 10000) AS from_second
  FROM iqueries q WHERE qid = 1;
-- an index built on an empty table, then filled by inserts; and an unlogged table
CREATE TABLE iempty (id bigint, grp int, embedding l2v_embedding);
CREATE INDEX ON iempty USING l2v (embedding);
SELECT count(*) AS empty_rows FROM (SELECT id FROM iempty ORDER BY embedding <~> (SELECT q FROM iqueries WHERE qid = 1) LIMIT 5) s;
INSERT INTO iempty SELECT id, grp, embedding FROM iscans WHERE id <= 150;
SELECT count(*) AS checks, bool_and(index_matches_brute_force('iempty', q, k)) AS exact_filled_by_inserts FROM iqueries, ks;
CREATE UNLOGGED TABLE iunlogged (id bigint, grp int, embedding l2v_embedding);
INSERT INTO iunlogged SELECT id, grp, embedding FROM iscans WHERE id <= 100;
CREATE INDEX ON iunlogged USING l2v (embedding);
SELECT count(*) AS checks, bool_and(index_matches_brute_force('iunlogged', q, k)) AS exact_unlogged FROM iqueries, ks;
-- anytime mode: a budget of rows to score makes the scan approximate, and says so
SET l2v.max_evaluations = 20;
SELECT count(*) AS rows FROM (SELECT id FROM iscans ORDER BY embedding <~> (SELECT q FROM iqueries WHERE qid = 1) LIMIT 10) s;
SELECT (l2v_last_scan_stats()->>'rows_scored')::int < 100 AS few_scored;
RESET l2v.max_evaluations;
-- a time budget works the same way (1 ms: it may or may not stop, but rows always come)
SET l2v.max_time_ms = 1;
SELECT count(*) AS rows FROM (SELECT id FROM iscans ORDER BY embedding <~> (SELECT q FROM iqueries WHERE qid = 1) LIMIT 10) s;
RESET l2v.max_time_ms;
-- leaves by box distance (l2v.anytime_order; auto, the default, takes it for the built-in
-- monotone head): a budget stops it as well; one that covers every row scores every leaf, and
-- the answer is the exact one (filters included)
SHOW l2v.anytime_order;
SET l2v.anytime_order = 'distance';
SET l2v.max_evaluations = 20;
SELECT count(*) AS rows FROM (SELECT id FROM iscans ORDER BY embedding <~> (SELECT q FROM iqueries WHERE qid = 1) LIMIT 10) s;
SELECT (l2v_last_scan_stats()->>'rows_scored')::int < 100 AS few_scored_by_distance, (l2v_last_scan_stats()->>'exact')::boolean AS exact_by_distance;
SET l2v.max_evaluations = 1000000;
SELECT count(*) AS checks, bool_and(index_matches_brute_force('iscans', q, k, g)) AS exact_by_distance_covering_all
  FROM iqueries, (VALUES (1), (50)) ks(k), (VALUES (NULL), (3)) gs(g);
RESET l2v.max_evaluations;
-- the distance gate: with k = 5 (a gate of 20 rows) most of the 400 rows read are held back,
-- not scored with the similarity; pulled past k, every row still comes out, once
SET l2v.search_k = 5;
SET l2v.max_evaluations = 400;
SELECT count(*) = (SELECT count(*) FROM iscans WHERE embedding IS NOT NULL) AS every_row, count(DISTINCT id) = count(*) AS each_once
  FROM (SELECT id FROM iscans ORDER BY embedding <~> (SELECT q FROM iqueries WHERE qid = 1) LIMIT 100000) s;
SELECT count(*) AS rows FROM (SELECT id FROM iscans ORDER BY embedding <~> (SELECT q FROM iqueries WHERE qid = 77) LIMIT 5) s;
SELECT (s->>'rows_held')::int > (s->>'rows_scored')::int / 2 AS most_held,
       (s->>'rows_exact')::int + (s->>'rows_held')::int <= (s->>'rows_scored')::int AS held_not_scored
  FROM l2v_last_scan_stats() s;
RESET l2v.search_k;
SET l2v.max_evaluations = 1000000;
SET l2v.anytime_order = 'nearest';
RESET l2v.anytime_order;
SELECT count(*) AS rows FROM (SELECT id FROM iscans ORDER BY embedding <~> (SELECT q FROM iqueries WHERE qid = 1) LIMIT 10) s;
SELECT (l2v_last_scan_stats()->>'exact')::boolean AS exact_again;
-- leaf pages read again through the buffer an earlier scan found them in (ReadRecentBuffer)
-- still count in the index's statistics, a block a leaf, as ReadBuffer's reads do
SELECT pg_stat_force_next_flush();
SELECT idx_blks_hit + idx_blks_read AS blks_before FROM pg_statio_user_indexes WHERE indexrelname = 'iscans_l2v' \gset
SELECT count(*) AS rows FROM (SELECT id FROM iscans ORDER BY embedding <~> (SELECT q FROM iqueries WHERE qid = 1) LIMIT 10) s;
SELECT (l2v_last_scan_stats()->>'leaves_visited')::int AS leaves_read \gset
SELECT pg_stat_force_next_flush();
SELECT idx_blks_hit + idx_blks_read - :blks_before >= :leaves_read AND :leaves_read > 0 AS leaf_reads_counted
  FROM pg_statio_user_indexes WHERE indexrelname = 'iscans_l2v';
-- a NULL query: rows come back (all at distance NULL), no crash
SELECT count(*) AS rows FROM (SELECT id FROM iscans ORDER BY embedding <~> NULL LIMIT 7) s;
-- without ORDER BY the index is never used
EXPLAIN (COSTS OFF) SELECT count(*) FROM iscans WHERE embedding IS NOT NULL;
-- not even when seq scans are disabled and no column is needed (no index-only scans)
EXPLAIN (COSTS OFF) SELECT count(*) FROM iscans2;
SELECT count(*) AS counted FROM iscans2;
RESET enable_seqscan;
-- bad definitions
CREATE INDEX ON iscans USING l2v (grp);
CREATE INDEX ON iscans USING l2v (embedding, embedding);
CREATE INDEX ON iscans USING l2v (embedding) WITH (leaf_size = 1);
CREATE INDEX ON iscans USING l2v (embedding) WITH (leaf_size = 1000);
CREATE INDEX ON iscans USING l2v (embedding) WITH (nope = 3);
-- the check refuses what is not an l2v index
SELECT l2v_index_check('iscans');
SELECT l2v_index_check('iscans_pkey');
SELECT 'alive' AS backend;
