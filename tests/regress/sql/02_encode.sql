-- l2v_encode: scan -> bitmap -> encoder -> embedding. Values depend on the trained model,
-- so these tests check properties, not numbers.
SELECT l2v_encode(test_room(4, 3), (-pi() / 2)::real, (pi() / 179)::real) IS NOT NULL AS encodes;
SELECT l2v_encode(test_room(4, 3), (-pi() / 2)::real, (pi() / 179)::real)
     = l2v_encode(test_room(4, 3), (-pi() / 2)::real, (pi() / 179)::real) AS deterministic;
SELECT l2v_encode(test_room(4, 3), (-pi() / 2)::real, (pi() / 179)::real)
    <> l2v_encode(test_room(12, 3), (-pi() / 2)::real, (pi() / 179)::real) AS scenes_differ;
-- range_max: readings at or above it are "no return"; default 10 m
SELECT l2v_bitmap_pixels(ARRAY[1, 2, 3, 12]::real[], -0.1, 0.1) AS default_10m,
       l2v_bitmap_pixels(ARRAY[1, 2, 3, 12]::real[], -0.1, 0.1, 2.5) AS max_2_5m,
       l2v_bitmap_pixels(ARRAY[1, 'NaN', 'Infinity', '-Infinity', -1, 0, NULL, 2]::real[], -0.1, 0.03) AS no_returns_skipped;
SELECT l2v_encode(ARRAY[1, 'NaN', NULL, 2]::real[], -0.1, 0.03) IS NOT NULL AS nan_and_null_are_no_return;
-- an all-"no return" scan is an empty bitmap, still a valid embedding
SELECT l2v_encode(array_fill('NaN'::real, ARRAY[180]), -1.5, 0.017) IS NOT NULL AS empty_scan;
-- partial scans (the paper's subset queries): a window of beams
SELECT l2v_encode(test_room(4, 3), (-pi() / 2)::real, (pi() / 179)::real, 0, 179)
     = l2v_encode(test_room(4, 3), (-pi() / 2)::real, (pi() / 179)::real) AS full_window_is_whole_scan;
SELECT l2v_encode(test_room(4, 3), (-pi() / 2)::real, (pi() / 179)::real, 60, 120)
    <> l2v_encode(test_room(4, 3), (-pi() / 2)::real, (pi() / 179)::real) AS window_differs;
-- l2v_render: the bitmap as PNG
SELECT substring(l2v_render(test_room(4, 3), (-pi() / 2)::real, (pi() / 179)::real) FROM 1 FOR 8) = '\x89504e470d0a1a0a'::bytea AS png_signature;
SELECT l2v_bitmap_pixels(test_room(4, 3), (-pi() / 2)::real, (pi() / 179)::real) > 50 AS room_has_pixels;
-- bad input: each a clear ERROR, and the session goes on
SELECT l2v_encode(ARRAY[]::real[], 0, 0.1);
SELECT l2v_encode(NULL, 0, 0.1);
SELECT l2v_encode(ARRAY[1, 2]::real[], NULL, 0.1);
SELECT l2v_encode(ARRAY[1, 2]::real[], 0, 0);
SELECT l2v_encode(ARRAY[1, 2]::real[], 0, -0.1);
SELECT l2v_encode(ARRAY[1, 2]::real[], 0, 'NaN');
SELECT l2v_encode(ARRAY[1, 2]::real[], 'Infinity', 0.1);
SELECT l2v_encode(ARRAY[1, 2]::real[], 0, 0.1, 0);
SELECT l2v_encode(ARRAY[1, 2]::real[], 0, 0.1, -5);
SELECT l2v_encode(array_fill(1::real, ARRAY[200000]), 0, 0.00001);
SELECT l2v_encode(array_fill(1::real, ARRAY[100]), 0, 1);
SELECT l2v_encode(test_room(4, 3), -1.5, 0.017, 100, 50);
SELECT l2v_encode(test_room(4, 3), -1.5, 0.017, -1, 50);
SELECT l2v_encode(test_room(4, 3), -1.5, 0.017, 0, 180);
SELECT l2v_encode(test_room(4, 3), -1.5, 0.017, NULL, 10);
SELECT l2v_render(ARRAY[]::real[], 0, 0.1);
SELECT 'alive' AS backend;
