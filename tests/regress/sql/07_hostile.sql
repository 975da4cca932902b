-- Hostile input: every case a clear ERROR (or a defined, harmless result), and the backend
-- survives (SELECT 1 after each group). Only booleans, counts and error messages are
-- printed, never model-dependent numbers. Cases the earlier suites cover are not repeated.
\getenv builddir PG_ABS_BUILDDIR
\set bundles :builddir/bundles
-- hostile_error(sql, mask): the SQLSTATE and message sql fails with ('no error' if none),
-- with mask (a machine-dependent path), sha256 digests and layer shapes (model-dependent) masked.
CREATE FUNCTION hostile_error(sql text, mask text DEFAULT NULL) RETURNS text LANGUAGE plpgsql AS $$
DECLARE msg text; st text;
BEGIN
  EXECUTE sql;
  RETURN 'no error';
EXCEPTION WHEN OTHERS THEN
  GET STACKED DIAGNOSTICS msg = MESSAGE_TEXT, st = RETURNED_SQLSTATE;
  IF mask IS NOT NULL THEN msg := replace(msg, mask, '<bundles>'); END IF;
  RETURN st || ': ' || regexp_replace(regexp_replace(msg, '[0-9a-f]{64}', '<sha256>', 'g'), '[0-9]+×[0-9]+', '<n>×<m>', 'g');
END $$;
-- 1. text input of l2v_embedding: spellings of NaN/infinity, malformed numbers, huge input
SELECT '[-inf,2,3,4,5,6,7,8,9,10,11,12,13,14,15,16,17,18,19,20,21,22,23,24,25,26,27,28,29,30,31,32]'::l2v_embedding;
SELECT '[1,2,3,4,5,6,7,8,9,10,11,12,13,14,15,16,17,18,19,20,21,22,23,24,25,26,27,28,29,30,31,-Infinity]'::l2v_embedding;
SELECT '[1,2,3,4,5,6,7,8,9,10,11,12,13,14,15,16,17,18,19,20,21,22,23,24,25,26,27,28,29,30, nan ,32]'::l2v_embedding;
SELECT '[1,2,3,4,5,6,7,8,9,10,11,12,13,14,15,16,17,18,19,20,21,22,23,24,25,26,27,28,29,30,31,-1e39]'::l2v_embedding;
SELECT '[1,,3,4,5,6,7,8,9,10,11,12,13,14,15,16,17,18,19,20,21,22,23,24,25,26,27,28,29,30,31,32]'::l2v_embedding;
SELECT '[1,2,3,4,5,6,7,8,9,10,11,12,13,14,15,16,17,18,19,20,21,22,23,24,25,26,27,28,29,30,31,32,]'::l2v_embedding;
SELECT '[0x10,2,3,4,5,6,7,8,9,10,11,12,13,14,15,16,17,18,19,20,21,22,23,24,25,26,27,28,29,30,31,32]'::l2v_embedding;
SELECT '[[1,2,3,4,5,6,7,8,9,10,11,12,13,14,15,16,17,18,19,20,21,22,23,24,25,26,27,28,29,30,31,32]]'::l2v_embedding;
SELECT '[１,2,3,4,5,6,7,8,9,10,11,12,13,14,15,16,17,18,19,20,21,22,23,24,25,26,27,28,29,30,31,32]'::l2v_embedding;
SELECT '[1,2,3,4,5,6,7,8,9,10,11,12,13,14,15,16,17,18,19,20,21,22,23,24,25,26,27,28,29,30,31,32'::l2v_embedding;
SELECT ''::l2v_embedding;
SELECT ('[' || repeat('1,', 1000000) || '1]')::l2v_embedding;
SELECT ('[' || repeat('9', 100000) || ',2,3,4,5,6,7,8,9,10,11,12,13,14,15,16,17,18,19,20,21,22,23,24,25,26,27,28,29,30,31,32]')::l2v_embedding;
-- accepted: underflow to zero, tabs and newlines as whitespace, the largest magnitude (1e9);
-- refused: the largest finite float4 (it would overflow the similarity network)
SELECT '[1e-50,2,3,4,5,6,7,8,9,10,11,12,13,14,15,16,17,18,19,20,21,22,23,24,25,26,27,28,29,30,31,32]'::l2v_embedding IS NOT NULL AS underflow_ok,
       E'[\t1,\n2,3,4,5,6,7,8,9,10,11,12,13,14,15,16,17,18,19,20,21,22,23,24,25,26,27,28,29,30,31,1e9]'::l2v_embedding IS NOT NULL AS whitespace_and_max_ok;
SELECT '[1,2,3,4,5,6,7,8,9,10,11,12,13,14,15,16,17,18,19,20,21,22,23,24,25,26,27,28,29,30,31,3.4028235e38]'::l2v_embedding;
SELECT 1 AS alive;
-- 2. casts from real[]: empty, NULL array, all NULL, infinity, multi-dimensional, other bounds
SELECT '{}'::real[]::l2v_embedding;
SELECT NULL::real[]::l2v_embedding IS NULL AS null_stays_null;
SELECT array_fill(NULL::real, ARRAY[32])::l2v_embedding;
SELECT (array_fill(1::real, ARRAY[31]) || '-Infinity'::real)::l2v_embedding;
SELECT array_fill(1::real, ARRAY[1000000])::l2v_embedding;
-- a 2×16 array and one indexed from 5 hold 32 values, but are not a vector: refused
SELECT ARRAY[array_fill(1::real, ARRAY[16]), array_fill(2::real, ARRAY[16])]::l2v_embedding;
SELECT ('[5:36]={' || array_to_string(array_fill(3::real, ARRAY[32]), ',') || '}')::real[]::l2v_embedding;
SELECT 1 AS alive;
-- 3. binary input (COPY FROM ... FORMAT binary): fields of 4 and 132 bytes, NaN and inf bits
CREATE TABLE hostile_bin (e l2v_embedding);
-- hostile_copy_file(path, field): a binary COPY file of one row whose one field is field
CREATE FUNCTION hostile_copy_file(path text, field bytea) RETURNS boolean LANGUAGE plpgsql AS $$
DECLARE lo oid;
BEGIN
  lo := lo_from_bytea(0, '\x5047434f50590aff0d0a00'::bytea || '\x0000000000000000'::bytea
                         || '\x0001'::bytea || int4send(length(field)) || field || '\xffff'::bytea);
  PERFORM lo_export(lo, path);
  RETURN lo_unlink(lo) = 1;
END $$;
\set binfile :builddir/hostile.bin
SELECT format('COPY hostile_bin FROM %L (FORMAT binary)', :'binfile') AS copy_from \gset
SELECT hostile_copy_file(:'binfile', '\x3f800000') AS written, hostile_error(:'copy_from', :'builddir') AS four_bytes;
SELECT hostile_copy_file(:'binfile', decode(repeat('3f800000', 33), 'hex')) AS written, hostile_error(:'copy_from', :'builddir') AS bytes_132;
SELECT hostile_copy_file(:'binfile', decode(repeat('7fc00000', 32), 'hex')) AS written, hostile_error(:'copy_from', :'builddir') AS nan_bits;
SELECT hostile_copy_file(:'binfile', decode(repeat('7f800000', 32), 'hex')) AS written, hostile_error(:'copy_from', :'builddir') AS inf_bits;
SELECT hostile_copy_file(:'binfile', decode(repeat('3f800000', 32), 'hex')) AS written, hostile_error(:'copy_from', :'builddir') AS well_formed;
SELECT count(*) AS rows_loaded FROM hostile_bin;
SELECT 1 AS alive;
-- 4. l2v_encode / l2v_render / l2v_bitmap_pixels: huge scans, extreme geometry
SELECT l2v_encode(array_fill(1::real, ARRAY[1000000]), 0, 0.000001);
SELECT l2v_render(array_fill(1::real, ARRAY[1000000]), 0, 0.000001);
SELECT l2v_bitmap_pixels(array_fill(1::real, ARRAY[1000000]), 0, 0.000001);
SELECT l2v_encode(ARRAY[1, 2]::real[], 'NaN', 0.1);
SELECT l2v_encode(ARRAY[1, 2]::real[], '-Infinity', 0.1);
SELECT l2v_encode(ARRAY[1, 2]::real[], 0, 'Infinity');
SELECT l2v_encode(ARRAY[1, 2]::real[], 0, 3e38);
SELECT l2v_encode(ARRAY[1, 2]::real[], 0, 0.1, 0::real);
SELECT l2v_encode(ARRAY[1, 2]::real[], 0, 0.1, -1::real);
SELECT l2v_encode(ARRAY[1, 2]::real[], 0, 0.1, 'NaN'::real);
SELECT l2v_encode(ARRAY[1, 2]::real[], 0, 0.1, NULL::real);
SELECT l2v_render(ARRAY[1, 2]::real[], 0, 0.1, 'NaN'::real);
SELECT l2v_bitmap_pixels(ARRAY[1, 2]::real[], 'Infinity', 0.1);
SELECT l2v_encode(ARRAY[1, 2]::real[], 0, 0.1, 0, 2147483647);
SELECT l2v_encode(ARRAY[1, 2]::real[], 0, 0.1, -2147483648, 1);
SELECT l2v_encode(ARRAY[1, 2]::real[], 0, 0.1, 0, NULL);
-- accepted: the beam limit itself, all ranges infinite or NaN (no returns), an infinite
-- range_max (every finite reading a return), a huge finite angle_min, tiny increments
SELECT l2v_encode(array_fill(1::real, ARRAY[100000]), 0, 0.00001) IS NOT NULL AS beam_limit_ok,
       l2v_encode(ARRAY['Infinity', '-Infinity', 'NaN']::real[], 0, 0.1) IS NOT NULL AS no_returns_ok,
       l2v_encode(ARRAY[1e30, 1, 1e-30]::real[], 0, 0.1, 'Infinity'::real) IS NOT NULL AS infinite_range_max_ok,
       l2v_encode(ARRAY[1, 2]::real[], 3e38, 0.1) IS NOT NULL AS huge_angle_ok,
       l2v_encode(ARRAY[1, 2]::real[], 0, 1e-45::real) IS NOT NULL AS tiny_increment_ok,
       l2v_bitmap_pixels(ARRAY[1e30, 1e-30, -0.0]::real[], 0, 0.1, 'Infinity'::real) AS pixels_of_far_and_near;
SELECT 1 AS alive;
-- 5. similarity and the index at the edges of float4: no crash, index = brute force
SELECT l2v_similarity(array_fill(1e9::real, ARRAY[32])::l2v_embedding, array_fill(-1e9::real, ARRAY[32])::l2v_embedding) BETWEEN 0 AND 1 AS extreme_in_unit_interval;
-- magnitudes that would overflow the network (inf - inf = NaN) are refused at input; the
-- largest allowed (1e9) of both signs still scores inside (0, 1)
SELECT (array_fill(3.4e38::real, ARRAY[16]) || array_fill(-3.4e38::real, ARRAY[16]))::l2v_embedding;
SELECT l2v_similarity((array_fill(1e9::real, ARRAY[16]) || array_fill(-1e9::real, ARRAY[16]))::l2v_embedding,
                      array_fill(1::real, ARRAY[32])::l2v_embedding) BETWEEN 0 AND 1 AS mixed_extreme_in_unit_interval;
CREATE TABLE hostile_idx (id bigint, embedding l2v_embedding);
INSERT INTO hostile_idx SELECT i, ARRAY(SELECT (sin(i * 12.9898 + d * 78.233) * 0.8)::real FROM generate_series(1, 32) d)::l2v_embedding
  FROM generate_series(1, 300) i;
INSERT INTO hostile_idx VALUES (-1, array_fill(1e9::real, ARRAY[32])), (-2, array_fill(-1e9::real, ARRAY[32])),
  (-3, array_fill(1e9::real, ARRAY[16]) || array_fill(-1e9::real, ARRAY[16])), (-4, array_fill(1e-45::real, ARRAY[32])), (-5, NULL);
CREATE INDEX hostile_idx_l2v ON hostile_idx USING l2v (embedding) WITH (leaf_size = 16);
SET enable_seqscan = off;
SELECT count(*) AS queries, bool_and((SELECT count(*) FROM (SELECT id FROM hostile_idx ORDER BY embedding <~> q.embedding LIMIT 1000) s) = 304) AS every_row_once
  FROM hostile_idx q WHERE q.id IN (-1, -2, -3, -4, 1, 2);
RESET enable_seqscan;
SELECT 1 AS alive;
-- 6. l2v_topk and the registry: NULL k, k at and past its limit, no table, a sequence,
-- NULL and injected column names
SELECT l2v_register_collection('hostile_idx');
SELECT * FROM l2v_topk(array_fill(0::real, ARRAY[32])::l2v_embedding, NULL);
SELECT count(*) AS all_rows_for_max_k FROM l2v_topk(array_fill(0::real, ARRAY[32])::l2v_embedding, 1000000, 'hostile_idx');
SELECT * FROM l2v_topk(array_fill(0::real, ARRAY[32])::l2v_embedding, 1000001);
SELECT * FROM l2v_topk(array_fill(0::real, ARRAY[32])::l2v_embedding, -2147483648);
SELECT * FROM l2v_topk(array_fill(0::real, ARRAY[32])::l2v_embedding, 5, 0::oid::regclass);
CREATE SEQUENCE hostile_seq;
SELECT l2v_register_collection('hostile_seq');
SELECT l2v_register_collection('hostile_idx', NULL);
SELECT l2v_register_collection('hostile_idx', 'id', 'embedding; DROP TABLE hostile_idx');
SELECT l2v_unregister_collection('pg_class') AS unregistered_a_catalog;
SELECT count(*) AS still_there FROM hostile_idx;
SELECT 1 AS alive;
-- 7. wrong types: each refused by the parser or the cast rules
SELECT l2v_encode(ARRAY['a', 'b'], 0, 0.1);
SELECT l2v_encode(ARRAY[1, 2]::real[], 0);
SELECT l2v_similarity(array_fill(0::real, ARRAY[32]), array_fill(0::real, ARRAY[32]));
SELECT l2v_similarity('[1]'::text, '[1]'::text);
SELECT * FROM l2v_topk(array_fill(0::real, ARRAY[32])::l2v_embedding, 'ten');
SELECT 1 AS alive;
-- 8. damaged model bundles (made by scripts/regress.sh): an ERROR on first use of the
-- bundle, then RESET and everything works again
SELECT set_config('l2v.model_dir', :'bundles' || '/truncated_similarity', false) IS NOT NULL AS set;
SELECT hostile_error('SELECT l2v_similarity(array_fill(0::real, ARRAY[32])::l2v_embedding, array_fill(0::real, ARRAY[32])::l2v_embedding)', :'bundles');
SELECT set_config('l2v.model_dir', :'bundles' || '/garbled_similarity', false) IS NOT NULL AS set;
SELECT hostile_error('SELECT l2v_similarity(array_fill(0::real, ARRAY[32])::l2v_embedding, array_fill(0::real, ARRAY[32])::l2v_embedding)', :'bundles');
SELECT set_config('l2v.model_dir', :'bundles' || '/wrong_shape_similarity', false) IS NOT NULL AS set;
SELECT hostile_error('SELECT l2v_similarity(array_fill(0::real, ARRAY[32])::l2v_embedding, array_fill(0::real, ARRAY[32])::l2v_embedding)', :'bundles');
SELECT hostile_error('SELECT count(*) FROM (SELECT id FROM hostile_idx ORDER BY embedding <~> array_fill(0::real, ARRAY[32])::l2v_embedding LIMIT 3) s', :'bundles') AS index_scan;
SELECT set_config('l2v.model_dir', :'bundles' || '/empty_manifest', false) IS NOT NULL AS set;
SELECT hostile_error('SELECT l2v_model_info()', :'bundles');
-- a damaged encoder, each in a fresh backend (one ONNX Runtime environment per process)
\c
SELECT set_config('l2v.model_dir', :'bundles' || '/truncated_encoder', false) IS NOT NULL AS set;
SELECT hostile_error('SELECT l2v_encode(ARRAY[1, 2]::real[], 0, 0.1)', :'bundles');
-- the retry fails as the first try did (not on ONNX Runtime's one environment per process)
SELECT hostile_error('SELECT l2v_encode(ARRAY[1, 2]::real[], 0, 0.1)', :'bundles') AS again;
\c
SELECT set_config('l2v.model_dir', :'bundles' || '/garbled_encoder', false) IS NOT NULL AS set;
SELECT hostile_error('SELECT l2v_encode(ARRAY[1, 2]::real[], 0, 0.1)', :'bundles');
RESET l2v.model_dir;
-- ONNX Runtime's environment is made once per process and shared, so after a damaged
-- bundle the built-in encoder loads in the same backend
SELECT hostile_error('SELECT l2v_encode(ARRAY[1, 2]::real[], 0, 0.1)', :'bundles') AS encodes_after_reset;
\c
SELECT l2v_encode(ARRAY[1, 2]::real[], 0, 0.1) IS NOT NULL AS encodes_in_a_fresh_backend,
       l2v_model_info()->>'source' AS source;
SELECT 1 AS alive;
