-- l2v_similarity (learned, in (0,1)) and row <~> query = 1 - l2v_similarity(query, row).
CREATE TABLE rooms AS
  SELECT i AS id, w, h, l2v_encode(test_room(w, h), (-pi() / 2)::real, (pi() / 179)::real) AS e
  FROM (VALUES (1, 3.0, 2.0), (2, 4.0, 3.0), (3, 8.0, 2.0), (4, 2.0, 8.0), (5, 12.0, 12.0), (6, 6.0, 6.0)) v(i, w, h);
SELECT bool_and(l2v_similarity(a.e, b.e) > 0 AND l2v_similarity(a.e, b.e) < 1) AS in_open_unit_interval,
       bool_and(abs((a.e <~> b.e) - (1 - l2v_similarity(b.e, a.e))) < 1e-6) AS operator_is_one_minus
  FROM rooms a, rooms b;
SELECT l2v_similarity(NULL, e) IS NULL AS strict FROM rooms WHERE id = 1;
-- the similarity network is not symmetric in general: the left argument is the query
SELECT count(*) AS pairs FROM rooms a, rooms b WHERE a.id < b.id;
-- ORDER BY the operator works as a plain sort
SELECT count(*) AS ranked FROM (SELECT id FROM rooms ORDER BY e <~> (SELECT e FROM rooms WHERE id = 2) LIMIT 3) s;
SELECT l2v_similarity(e, '[1,2,3]') FROM rooms WHERE id = 1;
SELECT 'alive' AS backend;
