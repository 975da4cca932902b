-- laser2vec 0.3.0 → 0.4.0 (ALTER EXTENSION laser2vec UPDATE): SQL as people, BI tools and
-- drivers write it (issue 14). Only additions; nothing is rebuilt, no object changes.
--
-- - double precision forms of l2v_encode, l2v_render, l2v_bitmap_pixels (pi(), radians(),
--   psycopg's floats and lists): the same implementation as the real forms.
-- - casts to l2v_embedding from double precision[], numeric[], integer[] (assignment).
-- - <, <=, >, >= and default btree and hash operator classes (DISTINCT, GROUP BY, UNIQUE).
-- - <=>: an alias of <~> that Superset's SQL parser (sqlglot) accepts, added to the l2v
--   index's operator family, so existing l2v indexes serve it without a rebuild.
-- - l2v_topk_episodes: the best scan of each of the k best distinct passes.
-- - COMMENT ON every user-facing function, operator, cast and operator class.
-- The same statements as the generated install script (src/functions.rs, src/types.rs,
-- src/episodes.rs, src/comments.rs); tests/upgrade/upgrade.sh compares the two installs.

-- double precision forms (src/functions.rs)
CREATE  FUNCTION "l2v_encode"(
	"ranges" double precision[],
	"angle_min" double precision,
	"angle_increment" double precision,
	"range_max" double precision DEFAULT 10
) RETURNS l2v_embedding
STABLE PARALLEL SAFE
LANGUAGE c /* Rust */
AS 'MODULE_PATHNAME', 'l2v_encode_float8_wrapper';
CREATE  FUNCTION "l2v_encode"(
	"ranges" double precision[],
	"angle_min" double precision,
	"angle_increment" double precision,
	"range_max" double precision,
	"model" TEXT
) RETURNS l2v_embedding
IMMUTABLE PARALLEL SAFE
LANGUAGE c /* Rust */
AS 'MODULE_PATHNAME', 'l2v_encode_float8_with_model_wrapper';
CREATE  FUNCTION "l2v_encode"(
	"ranges" double precision[],
	"angle_min" double precision,
	"angle_increment" double precision,
	"first_beam" INT,
	"last_beam" INT,
	"range_max" double precision DEFAULT 10
) RETURNS l2v_embedding
STABLE PARALLEL SAFE
LANGUAGE c /* Rust */
AS 'MODULE_PATHNAME', 'l2v_encode_float8_window_wrapper';
CREATE  FUNCTION "l2v_encode"(
	"ranges" double precision[],
	"angle_min" double precision,
	"angle_increment" double precision,
	"first_beam" INT,
	"last_beam" INT,
	"range_max" double precision,
	"model" TEXT
) RETURNS l2v_embedding
IMMUTABLE PARALLEL SAFE
LANGUAGE c /* Rust */
AS 'MODULE_PATHNAME', 'l2v_encode_float8_window_with_model_wrapper';
CREATE  FUNCTION "l2v_render"(
	"ranges" double precision[],
	"angle_min" double precision,
	"angle_increment" double precision,
	"range_max" double precision DEFAULT 10
) RETURNS bytea
IMMUTABLE PARALLEL SAFE
LANGUAGE c /* Rust */
AS 'MODULE_PATHNAME', 'l2v_render_float8_wrapper';
CREATE  FUNCTION "l2v_bitmap_pixels"(
	"ranges" double precision[],
	"angle_min" double precision,
	"angle_increment" double precision,
	"range_max" double precision DEFAULT 10
) RETURNS INT
IMMUTABLE PARALLEL SAFE
LANGUAGE c /* Rust */
AS 'MODULE_PATHNAME', 'l2v_bitmap_pixels_float8_wrapper';
-- casts from other arrays, and the order of embeddings (src/types.rs)
CREATE  FUNCTION "l2v_embedding_from_array"(
	"a" double precision[]
) RETURNS l2v_embedding
IMMUTABLE STRICT PARALLEL SAFE
LANGUAGE c /* Rust */
AS 'MODULE_PATHNAME', 'l2v_embedding_from_float8_array_wrapper';
CREATE  FUNCTION "l2v_embedding_from_array"(
	"a" NUMERIC[]
) RETURNS l2v_embedding
IMMUTABLE STRICT PARALLEL SAFE
LANGUAGE c /* Rust */
AS 'MODULE_PATHNAME', 'l2v_embedding_from_numeric_array_wrapper';
CREATE  FUNCTION "l2v_embedding_from_array"(
	"a" INT[]
) RETURNS l2v_embedding
IMMUTABLE STRICT PARALLEL SAFE
LANGUAGE c /* Rust */
AS 'MODULE_PATHNAME', 'l2v_embedding_from_int4_array_wrapper';
CREATE  FUNCTION "l2v_embedding_cmp"(
	"a" l2v_embedding,
	"b" l2v_embedding
) RETURNS INT
IMMUTABLE STRICT PARALLEL SAFE
LANGUAGE c /* Rust */
AS 'MODULE_PATHNAME', 'l2v_embedding_cmp_wrapper';
CREATE  FUNCTION "l2v_embedding_lt"(
	"a" l2v_embedding,
	"b" l2v_embedding
) RETURNS bool
IMMUTABLE STRICT PARALLEL SAFE
LANGUAGE c /* Rust */
AS 'MODULE_PATHNAME', 'l2v_embedding_lt_wrapper';
CREATE  FUNCTION "l2v_embedding_le"(
	"a" l2v_embedding,
	"b" l2v_embedding
) RETURNS bool
IMMUTABLE STRICT PARALLEL SAFE
LANGUAGE c /* Rust */
AS 'MODULE_PATHNAME', 'l2v_embedding_le_wrapper';
CREATE  FUNCTION "l2v_embedding_gt"(
	"a" l2v_embedding,
	"b" l2v_embedding
) RETURNS bool
IMMUTABLE STRICT PARALLEL SAFE
LANGUAGE c /* Rust */
AS 'MODULE_PATHNAME', 'l2v_embedding_gt_wrapper';
CREATE  FUNCTION "l2v_embedding_ge"(
	"a" l2v_embedding,
	"b" l2v_embedding
) RETURNS bool
IMMUTABLE STRICT PARALLEL SAFE
LANGUAGE c /* Rust */
AS 'MODULE_PATHNAME', 'l2v_embedding_ge_wrapper';
CREATE  FUNCTION "l2v_embedding_hash"(
	"e" l2v_embedding
) RETURNS INT
IMMUTABLE STRICT PARALLEL SAFE
LANGUAGE c /* Rust */
AS 'MODULE_PATHNAME', 'l2v_embedding_hash_wrapper';
CREATE CAST (double precision[] AS l2v_embedding) WITH FUNCTION l2v_embedding_from_array(double precision[]) AS ASSIGNMENT;
CREATE CAST (numeric[] AS l2v_embedding) WITH FUNCTION l2v_embedding_from_array(numeric[]) AS ASSIGNMENT;
CREATE CAST (integer[] AS l2v_embedding) WITH FUNCTION l2v_embedding_from_array(integer[]) AS ASSIGNMENT;
CREATE OPERATOR < (
    LEFTARG = l2v_embedding, RIGHTARG = l2v_embedding, FUNCTION = l2v_embedding_lt,
    COMMUTATOR = >, NEGATOR = >=, RESTRICT = scalarltsel, JOIN = scalarltjoinsel
);
CREATE OPERATOR <= (
    LEFTARG = l2v_embedding, RIGHTARG = l2v_embedding, FUNCTION = l2v_embedding_le,
    COMMUTATOR = >=, NEGATOR = >, RESTRICT = scalarlesel, JOIN = scalarlejoinsel
);
CREATE OPERATOR > (
    LEFTARG = l2v_embedding, RIGHTARG = l2v_embedding, FUNCTION = l2v_embedding_gt,
    COMMUTATOR = <, NEGATOR = <=, RESTRICT = scalargtsel, JOIN = scalargtjoinsel
);
CREATE OPERATOR >= (
    LEFTARG = l2v_embedding, RIGHTARG = l2v_embedding, FUNCTION = l2v_embedding_ge,
    COMMUTATOR = <=, NEGATOR = <, RESTRICT = scalargesel, JOIN = scalargejoinsel
);
CREATE OPERATOR CLASS l2v_embedding_btree_ops DEFAULT FOR TYPE l2v_embedding USING btree AS
    OPERATOR 1 <, OPERATOR 2 <=, OPERATOR 3 =, OPERATOR 4 >=, OPERATOR 5 >,
    FUNCTION 1 l2v_embedding_cmp(l2v_embedding, l2v_embedding);
CREATE OPERATOR CLASS l2v_embedding_hash_ops DEFAULT FOR TYPE l2v_embedding USING hash AS
    OPERATOR 1 =,
    FUNCTION 1 l2v_embedding_hash(l2v_embedding);

-- <=> (src/functions.rs)
CREATE OPERATOR <=> (
    LEFTARG = l2v_embedding, RIGHTARG = l2v_embedding, FUNCTION = l2v_similarity_distance
);
ALTER OPERATOR FAMILY l2v_similarity_ops USING l2v ADD
    OPERATOR 2 <=> (l2v_embedding, l2v_embedding) FOR ORDER BY float_ops;

-- episodes (src/episodes.rs)
CREATE  FUNCTION "l2v_topk_episodes"(
	"query" l2v_embedding,
	"k" INT,
	"collection" regclass DEFAULT NULL,
	"gap" double precision DEFAULT 10,
	"time_column" TEXT DEFAULT 'stamp',
	"log_column" TEXT DEFAULT 'log'
) RETURNS TABLE (
	"id" bigint,
	"similarity" real
)
STABLE PARALLEL RESTRICTED
LANGUAGE c /* Rust */
AS 'MODULE_PATHNAME', 'l2v_topk_episodes_wrapper';

-- Comments on every user-facing object (src/comments.rs).
COMMENT ON FUNCTION l2v_embedding_in(cstring) IS 'Input function of l2v_embedding: text [f1,...,f32]';
COMMENT ON FUNCTION l2v_embedding_out(l2v_embedding) IS 'Output function of l2v_embedding: text [f1,...,f32], shortest round-trip floats';
COMMENT ON FUNCTION l2v_embedding_recv(internal) IS 'Binary input of l2v_embedding: 32 big-endian float4';
COMMENT ON FUNCTION l2v_embedding_send(l2v_embedding) IS 'Binary output of l2v_embedding: 32 big-endian float4';
COMMENT ON FUNCTION l2v_embedding_from_array(real[]) IS 'Cast real[] (32 finite elements, 1-D) to l2v_embedding';
COMMENT ON FUNCTION l2v_embedding_from_array(double precision[]) IS 'Cast double precision[] (32 finite elements, 1-D; what drivers send for a list of floats) to l2v_embedding';
COMMENT ON FUNCTION l2v_embedding_from_array(numeric[]) IS 'Cast numeric[] (32 finite elements, 1-D) to l2v_embedding';
COMMENT ON FUNCTION l2v_embedding_from_array(integer[]) IS 'Cast integer[] (32 elements, 1-D) to l2v_embedding';
COMMENT ON FUNCTION l2v_embedding_to_array(l2v_embedding) IS 'Cast l2v_embedding to real[] (its 32 components)';
COMMENT ON FUNCTION l2v_embedding_eq(l2v_embedding, l2v_embedding) IS 'Implementation of = for l2v_embedding: every component equal';
COMMENT ON FUNCTION l2v_embedding_ne(l2v_embedding, l2v_embedding) IS 'Implementation of <> for l2v_embedding';
COMMENT ON FUNCTION l2v_embedding_lt(l2v_embedding, l2v_embedding) IS 'Implementation of < for l2v_embedding (component-by-component order, for sorting; not similarity)';
COMMENT ON FUNCTION l2v_embedding_le(l2v_embedding, l2v_embedding) IS 'Implementation of <= for l2v_embedding (component-by-component order, for sorting; not similarity)';
COMMENT ON FUNCTION l2v_embedding_gt(l2v_embedding, l2v_embedding) IS 'Implementation of > for l2v_embedding (component-by-component order, for sorting; not similarity)';
COMMENT ON FUNCTION l2v_embedding_ge(l2v_embedding, l2v_embedding) IS 'Implementation of >= for l2v_embedding (component-by-component order, for sorting; not similarity)';
COMMENT ON FUNCTION l2v_embedding_cmp(l2v_embedding, l2v_embedding) IS 'btree comparison of l2v_embedding (-1, 0, 1): the total order behind ORDER BY embedding, DISTINCT, UNIQUE';
COMMENT ON FUNCTION l2v_embedding_hash(l2v_embedding) IS 'Hash of l2v_embedding consistent with =, for hash aggregation (GROUP BY, DISTINCT) and hash indexes';
COMMENT ON FUNCTION l2v_l2_distance(l2v_embedding, l2v_embedding) IS 'Euclidean distance of two embeddings (operator <->)';
COMMENT ON FUNCTION l2v_encode(real[], real, real, real) IS 'Embeds a scan (ranges, angle_min, angle_increment in radians, range_max) with the session''s model (l2v.model); STABLE';
COMMENT ON FUNCTION l2v_encode(real[], real, real, real, text) IS 'Embeds a scan with the named model; IMMUTABLE (generated columns, expression indexes)';
COMMENT ON FUNCTION l2v_encode(real[], real, real, integer, integer, real) IS 'Embeds beams first_beam..last_beam (0-based) of a scan only (a partial scan) with the session''s model';
COMMENT ON FUNCTION l2v_encode(real[], real, real, integer, integer, real, text) IS 'Embeds beams first_beam..last_beam (0-based) of a scan with the named model; IMMUTABLE';
COMMENT ON FUNCTION l2v_encode(double precision[], double precision, double precision, double precision) IS 'l2v_encode with double precision arguments (pi(), radians(), driver floats and lists): the same encoder';
COMMENT ON FUNCTION l2v_encode(double precision[], double precision, double precision, double precision, text) IS 'l2v_encode with double precision arguments and a named model; IMMUTABLE';
COMMENT ON FUNCTION l2v_encode(double precision[], double precision, double precision, integer, integer, double precision) IS 'Partial-scan l2v_encode with double precision arguments';
COMMENT ON FUNCTION l2v_encode(double precision[], double precision, double precision, integer, integer, double precision, text) IS 'Partial-scan l2v_encode with double precision arguments and a named model; IMMUTABLE';
COMMENT ON FUNCTION l2v_similarity(l2v_embedding, l2v_embedding) IS 'Learned similarity in (0, 1) of a row (second argument) to a query (first) under the session''s model; not symmetric';
COMMENT ON FUNCTION l2v_similarity(l2v_embedding, l2v_embedding, text) IS 'Learned similarity of a row (second argument) to a query (first) under the named model; IMMUTABLE';
COMMENT ON FUNCTION l2v_similarity_distance(l2v_embedding, l2v_embedding) IS 'row <~> query and row <=> query: 1 - l2v_similarity(query, row)';
COMMENT ON FUNCTION l2v_similarity_support(internal) IS 'Planner support function: refuses scoring a collection with another model than its own';
COMMENT ON FUNCTION l2v_render(real[], real, real, real) IS 'The 256x256 bitmap the encoder sees for a scan, as PNG';
COMMENT ON FUNCTION l2v_render(double precision[], double precision, double precision, double precision) IS 'l2v_render with double precision arguments';
COMMENT ON FUNCTION l2v_bitmap_pixels(real[], real, real, real) IS 'Number of occupied pixels of a scan''s bitmap';
COMMENT ON FUNCTION l2v_bitmap_pixels(double precision[], double precision, double precision, double precision) IS 'l2v_bitmap_pixels with double precision arguments';
COMMENT ON FUNCTION l2v_models() IS 'The model bundles this server can use (built-in, l2v.model_dir, l2v.model_path); in_use marks the session''s';
COMMENT ON FUNCTION l2v_model_info() IS 'Manifest of the session''s model bundle, where it was loaded from, the ONNX Runtime library';
COMMENT ON FUNCTION l2v_topk(l2v_embedding, integer, regclass) IS 'Exact top-k rows (id, similarity) of a registered collection by learned similarity to the query, best first';
COMMENT ON FUNCTION l2v_topk_episodes(l2v_embedding, integer, regclass, double precision, text, text) IS 'The best scan (id, similarity) of each of the k best distinct passes: scans of one log at most gap apart in time_column are one pass';
COMMENT ON FUNCTION l2v_unregister_collection(regclass) IS 'Removes a table from l2v_collections (its owner only); true if it was registered';
COMMENT ON FUNCTION l2v_forget_dropped_collections() IS 'Event trigger function: removes the registry rows of dropped tables';
COMMENT ON FUNCTION l2v_index_check(regclass) IS 'Verifies an l2v index (pages, boxes, graph, every live heap row present); ERROR listing damage, else counts';
COMMENT ON FUNCTION l2v_last_scan_stats() IS 'Counts of this backend''s last l2v index scan: rows scored and returned, leaves sampled, expanded, pruned; exact or not';
COMMENT ON FUNCTION l2v_amhandler(internal) IS 'Handler of the l2v index access method';
COMMENT ON OPERATOR = (l2v_embedding, l2v_embedding) IS 'Equal: every component equal';
COMMENT ON OPERATOR <> (l2v_embedding, l2v_embedding) IS 'Not equal';
COMMENT ON OPERATOR < (l2v_embedding, l2v_embedding) IS 'Less than in the component-by-component order (for sorting and btree; not similarity)';
COMMENT ON OPERATOR <= (l2v_embedding, l2v_embedding) IS 'Less than or equal in the component-by-component order (not similarity)';
COMMENT ON OPERATOR > (l2v_embedding, l2v_embedding) IS 'Greater than in the component-by-component order (not similarity)';
COMMENT ON OPERATOR >= (l2v_embedding, l2v_embedding) IS 'Greater than or equal in the component-by-component order (not similarity)';
COMMENT ON OPERATOR <-> (l2v_embedding, l2v_embedding) IS 'Euclidean distance of embeddings (l2v_l2_distance), as pgvector''s <->';
COMMENT ON OPERATOR <=> (l2v_embedding, l2v_embedding) IS 'row <=> query = row <~> query = 1 - l2v_similarity(query, row), the spelling SQL parsers of BI tools (Superset) accept; served by the l2v index';
COMMENT ON CAST (real[] AS l2v_embedding) IS '32 finite float4, one-dimensional (assignment)';
COMMENT ON CAST (l2v_embedding AS real[]) IS 'The 32 components (assignment)';
COMMENT ON CAST (double precision[] AS l2v_embedding) IS '32 finite numbers, one-dimensional, rounded to float4 (assignment: INSERT of a driver''s list of floats)';
COMMENT ON CAST (numeric[] AS l2v_embedding) IS '32 finite numbers, one-dimensional, rounded to float4 (assignment)';
COMMENT ON CAST (integer[] AS l2v_embedding) IS '32 integers, one-dimensional, as float4 (assignment)';
COMMENT ON OPERATOR CLASS l2v_similarity_ops USING l2v IS 'Default l2v operator class: ORDER BY embedding <~> query (or <=>) by learned similarity';
COMMENT ON OPERATOR CLASS l2v_embedding_btree_ops USING btree IS 'Default btree operator class of l2v_embedding: a total order for sorting, DISTINCT, GROUP BY, UNIQUE (not similarity)';
COMMENT ON OPERATOR CLASS l2v_embedding_hash_ops USING hash IS 'Default hash operator class of l2v_embedding: hash aggregation, DISTINCT, hash indexes';
COMMENT ON EVENT TRIGGER l2v_forget_dropped_collections IS 'Removes the l2v_collections rows of dropped tables';
