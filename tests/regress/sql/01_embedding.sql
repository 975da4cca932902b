-- The l2v_embedding type: 32 float4, exactly 128 bytes, text and binary forms, casts, =.
SELECT pg_column_size('[1,2,3,4,5,6,7,8,9,10,11,12,13,14,15,16,17,18,19,20,21,22,23,24,25,26,27,28,29,30,31,32]'::l2v_embedding) AS bytes;
SELECT '[ 1, -2.5, 3e-3, 4,5,6,7,8,9,10,11,12,13,14,15,16,17,18,19,20,21,22,23,24,25,26,27,28,29,30,31,0.1 ]'::l2v_embedding AS text_form;
SELECT (array_fill(0.25::real, ARRAY[32])::l2v_embedding)::real[] = array_fill(0.25::real, ARRAY[32]) AS array_roundtrip;
SELECT array_fill(0.5::real, ARRAY[32])::l2v_embedding = array_fill(0.5::real, ARRAY[32])::l2v_embedding AS eq,
       array_fill(0.5::real, ARRAY[32])::l2v_embedding <> array_fill(0.6::real, ARRAY[32])::l2v_embedding AS ne;
SELECT round((array_fill(0::real, ARRAY[32])::l2v_embedding <-> array_fill(1::real, ARRAY[32])::l2v_embedding)::numeric, 4) AS l2;
-- text output parses back to the same bits
SELECT e::text::l2v_embedding = e AS text_roundtrip
  FROM (SELECT ARRAY(SELECT (i / 7.0)::real FROM generate_series(1, 32) i)::l2v_embedding e) s;
-- binary send/recv through COPY BINARY
CREATE TABLE emb_bin (id int, e l2v_embedding);
INSERT INTO emb_bin SELECT i, ARRAY(SELECT (i * j / 13.0)::real FROM generate_series(1, 32) j)::l2v_embedding FROM generate_series(1, 3) i;
COPY emb_bin TO '/tmp/l2v_regress_emb.bin' (FORMAT binary);
CREATE TABLE emb_bin2 (LIKE emb_bin);
COPY emb_bin2 FROM '/tmp/l2v_regress_emb.bin' (FORMAT binary);
SELECT count(*) AS same FROM emb_bin a JOIN emb_bin2 b USING (id) WHERE a.e = b.e;
SELECT length(l2v_embedding_send(e)) AS send_bytes FROM emb_bin WHERE id = 1;
SELECT pg_column_size(e) AS stored_bytes FROM emb_bin2 WHERE id = 1;
-- bad input: each a clear ERROR, and the session goes on
SELECT '[1,2,3]'::l2v_embedding;
SELECT 'not an embedding'::l2v_embedding;
SELECT '[]'::l2v_embedding;
SELECT '[1,2,3,4,5,6,7,8,9,10,11,12,13,14,15,16,17,18,19,20,21,22,23,24,25,26,27,28,29,30,31,32,33]'::l2v_embedding;
SELECT '[NaN,2,3,4,5,6,7,8,9,10,11,12,13,14,15,16,17,18,19,20,21,22,23,24,25,26,27,28,29,30,31,32]'::l2v_embedding;
SELECT '[1,2,3,4,5,6,7,8,9,10,11,12,13,14,15,16,17,18,19,20,21,22,23,24,25,26,27,28,29,30,31,inf]'::l2v_embedding;
SELECT '[1,2,3,4,5,6,7,8,9,10,11,12,13,14,15,16,17,18,19,20,21,22,23,24,25,26,27,28,29,30,31,1e39]'::l2v_embedding;
SELECT '[1,2,x,4,5,6,7,8,9,10,11,12,13,14,15,16,17,18,19,20,21,22,23,24,25,26,27,28,29,30,31,32]'::l2v_embedding;
SELECT ARRAY[1,2]::real[]::l2v_embedding;
SELECT (array_fill(1::real, ARRAY[31]) || NULL::real)::l2v_embedding;
SELECT (array_fill(1::real, ARRAY[31]) || 'NaN'::real)::l2v_embedding;
SELECT 'alive' AS backend;
