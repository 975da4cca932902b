-- l2v_topk in the leader of a parallel plan (l2v_topk is PARALLEL RESTRICTED: the plan's
-- subquery runs in workers, the function in the leader, in parallel mode). Its internal
-- queries are read-only, so a statement that has written with its command id (CREATE TABLE
-- AS) can still call it: before the fix they ran read-write once the transaction had an xid,
-- and SPI's CommandCounterIncrement raised "cannot start commands during a parallel
-- operation".
CREATE TABLE par_scans (id bigint, embedding l2v_embedding);
INSERT INTO par_scans SELECT i, array_fill(((i % 17) / 17.0)::real, ARRAY[32])::l2v_embedding
  FROM generate_series(1, 300) i;
ANALYZE par_scans;
SELECT l2v_register_collection('par_scans');
CREATE TABLE par_serial AS
  SELECT * FROM l2v_topk((SELECT embedding FROM par_scans WHERE id = 5), 20, 'par_scans');
SET max_parallel_workers_per_gather = 2;
SET parallel_setup_cost = 0;
SET parallel_tuple_cost = 0;
SET min_parallel_table_scan_size = 0;
EXPLAIN (COSTS OFF) CREATE TEMP TABLE par_a AS
  SELECT * FROM l2v_topk((SELECT embedding FROM par_scans WHERE id = 5), 20, 'par_scans');
CREATE TEMP TABLE par_a AS
  SELECT * FROM l2v_topk((SELECT embedding FROM par_scans WHERE id = 5), 20, 'par_scans');
SELECT count(*) AS rows, bool_and(s.id IS NOT NULL AND s.similarity = a.similarity) AS same_as_serial
  FROM par_a a LEFT JOIN par_serial s USING (id);
-- the same through an l2v index, and with the collection named by the setting
CREATE INDEX ON par_scans USING l2v (embedding);
SET l2v.collection = 'par_scans';
CREATE TEMP TABLE par_b AS SELECT * FROM l2v_topk((SELECT embedding FROM par_scans WHERE id = 5), 20);
SELECT count(*) AS rows, bool_and(s.id IS NOT NULL AND s.similarity = b.similarity) AS same_as_serial
  FROM par_b b LEFT JOIN par_serial s USING (id);
RESET l2v.collection;
-- after a write in the same transaction
BEGIN;
INSERT INTO par_scans VALUES (1000, NULL);
CREATE TEMP TABLE par_c AS
  SELECT * FROM l2v_topk((SELECT embedding FROM par_scans WHERE id = 5), 20, 'par_scans');
SELECT count(*) AS rows FROM par_c;
ROLLBACK;
RESET max_parallel_workers_per_gather;
RESET parallel_setup_cost;
RESET parallel_tuple_cost;
RESET min_parallel_table_scan_size;
SELECT l2v_unregister_collection('par_scans') AS unregistered;
DROP TABLE par_scans, par_serial;
