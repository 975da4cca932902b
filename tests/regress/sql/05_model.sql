-- The model bundle: identity, and clear errors naming the setting to fix.
SELECT l2v_model_info()->>'source' AS source,
       length(l2v_model_info()->>'model_id') AS id_length,
       (l2v_model_info()->'bitmap'->>'size')::int AS bitmap_size,
       (l2v_model_info()->>'embedding_dim')::int AS dim,
       l2v_model_info()->'files'->'encoder'->>'path' AS encoder,
       l2v_model_info() ? 'epsilon' AS has_epsilon;
-- a fresh backend with a missing ONNX Runtime library
\c
SET l2v.onnxruntime_library = '/nonexistent/libonnxruntime.so.1.32.0';
SELECT l2v_encode(test_room(4, 3), -1.5, 0.017);
RESET l2v.onnxruntime_library;
SELECT l2v_encode(test_room(4, 3), -1.5, 0.017) IS NOT NULL AS works_after_reset;
-- a missing and a damaged bundle directory
SET l2v.model_dir = '/nonexistent/bundle';
SELECT l2v_model_info();
COPY (SELECT 'this is not json') TO PROGRAM 'mkdir -p /tmp/l2v_regress_bad_model && cat > /tmp/l2v_regress_bad_model/manifest.json';
SET l2v.model_dir = '/tmp/l2v_regress_bad_model';
SELECT l2v_similarity(array_fill(0::real, ARRAY[32])::l2v_embedding, array_fill(0::real, ARRAY[32])::l2v_embedding);
RESET l2v.model_dir;
SELECT l2v_model_info()->>'source' AS back_to;
-- only superusers may point the server at files
CREATE ROLE l2v_regress_user;
SET ROLE l2v_regress_user;
SET l2v.model_dir = '/tmp';
SET l2v.onnxruntime_library = '/tmp/x.so';
SELECT l2v_similarity(array_fill(0::real, ARRAY[32])::l2v_embedding, array_fill(0::real, ARRAY[32])::l2v_embedding) > 0 AS user_can_score;
RESET ROLE;
DROP ROLE l2v_regress_user;
SELECT 'alive' AS backend;
