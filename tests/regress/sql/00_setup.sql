-- Shared fixtures: the extension and synthetic scans of rectangular rooms (robot at the
-- centre facing +x, 180 beams over 180 degrees, like the CARMEN logs).
CREATE EXTENSION laser2vec;
CREATE FUNCTION test_room(w float8, h float8, n int DEFAULT 180) RETURNS real[]
LANGUAGE sql IMMUTABLE AS $$
  SELECT array_agg(least(
           CASE WHEN abs(cos(a)) > 1e-9 THEN (w / 2) / abs(cos(a)) ELSE 1e9 END,
           CASE WHEN abs(sin(a)) > 1e-9 THEN (h / 2) / abs(sin(a)) ELSE 1e9 END)::real ORDER BY i)
  FROM (SELECT i, -pi() / 2 + i * pi() / (n - 1) AS a FROM generate_series(0, n - 1) i) b
$$;
SELECT array_length(test_room(4, 3), 1) AS beams, round((test_room(4, 3))[90]::numeric, 3) AS ahead;
