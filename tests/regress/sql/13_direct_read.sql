-- l2v_topk's direct read (src/direct_read.rs) gives exactly the answers of the read through
-- SQL (l2v.topk_direct_read = off): ids, similarity bits and ties, without and with an l2v
-- index, after deletes, updates and VACUUM (and new rows in the freed TIDs).
-- l2v_last_scan_stats() says which read ran.
CREATE TABLE dread (note text, id bigint, embedding l2v_embedding);
INSERT INTO dread SELECT 'r' || i, i, array_agg((sin((i % 700) * 12.9898 + d * 78.233) * 0.8)::real ORDER BY d)::l2v_embedding
  FROM generate_series(1, 2100) i, generate_series(1, 32) d GROUP BY i;  -- each embedding 3 times: ties
INSERT INTO dread VALUES ('no id', NULL, (SELECT embedding FROM dread WHERE id = 1)), ('no embedding', 5000, NULL);
SELECT l2v_register_collection('dread');
CREATE TABLE dread_answers (n serial, state text, read text, q bigint, k int, ids bigint[], sims real[]);
-- the answers of both reads for three queries and three k, recorded under `state`
CREATE FUNCTION dread_record(state text) RETURNS void LANGUAGE plpgsql AS $$
DECLARE direct boolean; q bigint; k int;
BEGIN
  FOREACH direct IN ARRAY ARRAY[true, false] LOOP
    PERFORM set_config('l2v.topk_direct_read', direct::text, true);
    FOREACH q IN ARRAY ARRAY[1, 698, 2099] LOOP  -- rows every step keeps
      FOREACH k IN ARRAY ARRAY[1, 50, 3000] LOOP
        INSERT INTO dread_answers
          (state, read, q, k, ids, sims) SELECT state, NULL, q, k, array_agg(t.id ORDER BY t.similarity DESC, t.id), array_agg(t.similarity ORDER BY t.similarity DESC, t.id)
            FROM l2v_topk((SELECT embedding FROM dread WHERE id = q), k, 'dread') t;
        UPDATE dread_answers SET read = l2v_last_scan_stats()->>'read' WHERE read IS NULL;
      END LOOP;
    END LOOP;
  END LOOP;
  PERFORM set_config('l2v.topk_direct_read', 'on', true);
END $$;
CREATE FUNCTION dread_compare() RETURNS TABLE (state text, reads text, queries bigint, identical boolean) LANGUAGE sql AS $$
  SELECT a.state, a.read || ' = ' || b.read, count(*), bool_and(a.ids = b.ids AND a.sims = b.sims)
    FROM dread_answers a JOIN dread_answers b ON b.state = a.state AND b.q = a.q AND b.k = a.k AND b.read LIKE 'sql%'
   WHERE a.read NOT LIKE 'sql%' GROUP BY a.state, a.read, b.read ORDER BY min(a.n)
$$;
SELECT dread_record('table');
DELETE FROM dread WHERE id % 7 = 0;
UPDATE dread SET embedding = (SELECT embedding FROM dread WHERE id = 698) WHERE id % 11 = 0;
SELECT dread_record('table, deleted and updated');
VACUUM dread;
INSERT INTO dread SELECT 'new', 10000 + id, embedding FROM dread WHERE id % 13 = 0;
SELECT dread_record('table, vacuumed, TIDs reused');
CREATE INDEX dread_l2v ON dread USING l2v (embedding);
SELECT dread_record('index');
-- with the index: deleted rows vacuumed away first, then new row versions (updates) and new
-- rows fill the freed TIDs, and the index has entries of both
DELETE FROM dread WHERE id % 5 = 0;
VACUUM dread;
UPDATE dread SET embedding = (SELECT embedding FROM dread WHERE id = 2099) WHERE id % 17 = 0;
INSERT INTO dread SELECT 'newer', 20000 + id, embedding FROM dread WHERE id % 19 = 0;
SELECT dread_record('index, vacuumed, updated, TIDs reused');
SELECT * FROM dread_compare();
-- the exact answer also equals the brute force in SQL
SELECT bool_and(a.ids = (SELECT array_agg(id) FROM (SELECT id FROM dread WHERE id IS NOT NULL AND embedding IS NOT NULL
         ORDER BY l2v_similarity((SELECT embedding FROM dread WHERE id = a.q), embedding) DESC, id LIMIT a.k) b)) AS equals_brute_force
  FROM dread_answers a WHERE a.state = 'index, vacuumed, updated, TIDs reused';
-- every visible row with an id and an embedding, and only those
SELECT (SELECT count(*) FROM l2v_topk((SELECT embedding FROM dread WHERE id = 1), 100000, 'dread'))
     = (SELECT count(*) FROM dread WHERE id IS NOT NULL AND embedding IS NOT NULL) AS every_visible_row;
SELECT l2v_last_scan_stats()->>'read' AS read;
DROP FUNCTION dread_compare();
DROP FUNCTION dread_record(text);
DROP TABLE dread_answers;
DROP TABLE dread;
