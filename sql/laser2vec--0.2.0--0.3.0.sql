-- laser2vec 0.2.0 → 0.3.0 (ALTER EXTENSION laser2vec UPDATE): security fixes, and models
-- side by side.
--
-- - The registry's owner policy is re-created with schema-qualified operators, and a new
--   policy lets anyone delete a row whose table no longer exists.
-- - l2v_register_collection checks column types by OID (a domain or another schema's type
--   named l2v_embedding is refused) and refuses views; both registry functions name every
--   function and operator schema-qualified.
-- - An event trigger removes a table's registry row when the table is dropped, and the rows
--   earlier versions left behind are deleted now.
-- - Models side by side: l2v_models(), l2v_encode and l2v_similarity with a named model
--   (IMMUTABLE); the forms that use the session's model (l2v.model) become STABLE, which
--   they are: their result depends on the model in force. Expression indexes and generated
--   columns made on them before stay as they are (PostgreSQL does not re-check them); new
--   ones must name the model. Registered collections keep the model they recorded, and
--   l2v_topk now searches each with its own model.
-- The existing C functions keep their names and signatures (the 0.3.0 library runs
-- l2v_index_check as the table's owner and l2v_topk's queries under a pinned search_path;
-- l2v indexes built by it record their model in the meta page, older ones read as unknown).

DROP POLICY l2v_collections_owner ON l2v_collections;
CREATE POLICY l2v_collections_owner ON l2v_collections FOR ALL
    USING (pg_catalog.pg_has_role((SELECT c.relowner FROM pg_catalog.pg_class c WHERE c.oid OPERATOR(pg_catalog.=) collection::pg_catalog.oid), 'USAGE'::pg_catalog.text))
    WITH CHECK (pg_catalog.pg_has_role((SELECT c.relowner FROM pg_catalog.pg_class c WHERE c.oid OPERATOR(pg_catalog.=) collection::pg_catalog.oid), 'USAGE'::pg_catalog.text));
CREATE POLICY l2v_collections_dangling ON l2v_collections FOR DELETE
    USING (NOT EXISTS (SELECT 1 FROM pg_catalog.pg_class c WHERE c.oid OPERATOR(pg_catalog.=) collection::pg_catalog.oid));
CREATE OR REPLACE FUNCTION l2v_register_collection(
    collection regclass, id_column name DEFAULT 'id', embedding_column name DEFAULT 'embedding'
) RETURNS void LANGUAGE plpgsql SET search_path = pg_catalog, pg_temp AS $fn$
DECLARE
    schema_name text := (SELECT n.nspname FROM pg_catalog.pg_extension e JOIN pg_catalog.pg_namespace n ON n.oid OPERATOR(pg_catalog.=) e.extnamespace
                          WHERE e.extname OPERATOR(pg_catalog.=) 'laser2vec'::pg_catalog.name);
    embedding_type pg_catalog.oid;
    kind pg_catalog."char";
    id_type pg_catalog.oid;
    emb_type pg_catalog.oid;
BEGIN
    SELECT t.oid INTO embedding_type FROM pg_catalog.pg_type t JOIN pg_catalog.pg_namespace n ON n.oid OPERATOR(pg_catalog.=) t.typnamespace
     WHERE n.nspname OPERATOR(pg_catalog.=) schema_name::pg_catalog.name AND t.typname OPERATOR(pg_catalog.=) 'l2v_embedding'::pg_catalog.name;
    SELECT c.relkind INTO kind FROM pg_catalog.pg_class c WHERE c.oid OPERATOR(pg_catalog.=) collection::pg_catalog.oid;
    IF kind IS NULL OR kind OPERATOR(pg_catalog.<>) ALL (ARRAY['r', 'p', 'm', 'f']::pg_catalog."char"[]) THEN
        RAISE EXCEPTION '% is not a table or materialized view', collection
            USING ERRCODE = 'wrong_object_type', HINT = 'A collection is a table (plain, partitioned or foreign) or a materialized view; not a view.';
    END IF;
    SELECT a.atttypid INTO id_type FROM pg_catalog.pg_attribute a
     WHERE a.attrelid OPERATOR(pg_catalog.=) collection::pg_catalog.oid AND a.attname OPERATOR(pg_catalog.=) id_column
       AND a.attnum OPERATOR(pg_catalog.>) 0::pg_catalog.int2 AND NOT a.attisdropped;
    IF id_type IS NULL THEN
        RAISE EXCEPTION 'table % has no column "%"', collection, id_column USING ERRCODE = 'undefined_column';
    END IF;
    -- By OID, not by name: a domain or a type of another schema called l2v_embedding (or
    -- bigint) is not the type.
    IF id_type OPERATOR(pg_catalog.<>) ALL (ARRAY[20, 23, 21]::pg_catalog.oid[]) THEN
        RAISE EXCEPTION 'column %.% is %, but the id column must be bigint (or integer)', collection, id_column, id_type::pg_catalog.regtype
            USING ERRCODE = 'datatype_mismatch';
    END IF;
    SELECT a.atttypid INTO emb_type FROM pg_catalog.pg_attribute a
     WHERE a.attrelid OPERATOR(pg_catalog.=) collection::pg_catalog.oid AND a.attname OPERATOR(pg_catalog.=) embedding_column
       AND a.attnum OPERATOR(pg_catalog.>) 0::pg_catalog.int2 AND NOT a.attisdropped;
    IF emb_type IS NULL THEN
        RAISE EXCEPTION 'table % has no column "%"', collection, embedding_column USING ERRCODE = 'undefined_column';
    END IF;
    IF emb_type OPERATOR(pg_catalog.<>) embedding_type THEN
        RAISE EXCEPTION 'column %.% is %, but the embedding column must be %.l2v_embedding', collection, embedding_column,
            emb_type::pg_catalog.regtype, pg_catalog.quote_ident(schema_name) USING ERRCODE = 'datatype_mismatch';
    END IF;
    EXECUTE pg_catalog.format(
        'INSERT INTO %I.l2v_collections (collection, id_column, embedding_column, model_id) VALUES ($1, $2, $3, %I.l2v_model_info() OPERATOR(pg_catalog.->>) ''model_id''::pg_catalog.text)
         ON CONFLICT (collection) DO UPDATE SET id_column = EXCLUDED.id_column, embedding_column = EXCLUDED.embedding_column,
             model_id = EXCLUDED.model_id, registered_at = pg_catalog.now()', schema_name, schema_name)
    USING collection, id_column, embedding_column;
END
$fn$;
COMMENT ON FUNCTION l2v_register_collection(regclass, name, name) IS 'Makes a table searchable by l2v_topk, recording the model in force';

CREATE OR REPLACE FUNCTION l2v_unregister_collection(collection regclass) RETURNS boolean
LANGUAGE plpgsql SET search_path = pg_catalog, pg_temp AS $fn$
DECLARE
    schema_name text := (SELECT n.nspname FROM pg_catalog.pg_extension e JOIN pg_catalog.pg_namespace n ON n.oid OPERATOR(pg_catalog.=) e.extnamespace
                          WHERE e.extname OPERATOR(pg_catalog.=) 'laser2vec'::pg_catalog.name);
    n int;
BEGIN
    EXECUTE pg_catalog.format('DELETE FROM %I.l2v_collections WHERE collection::pg_catalog.oid OPERATOR(pg_catalog.=) $1::pg_catalog.oid', schema_name)
    USING collection;
    GET DIAGNOSTICS n = ROW_COUNT;
    RETURN n OPERATOR(pg_catalog.>) 0;
END
$fn$;

-- A dropped table leaves the registry with it (DROP TABLE, DROP SCHEMA ... CASCADE, DROP
-- OWNED). SECURITY DEFINER (owned by the superuser who created the extension, which owns
-- l2v_collections and so is not bound by its row-level security): the dropping role may not
-- be the one that registered the table, and a failing event trigger would make its DROP
-- fail. It takes no input but PostgreSQL's own list of the objects this command dropped,
-- can only run as an event trigger, and pins search_path.
CREATE FUNCTION l2v_forget_dropped_collections() RETURNS event_trigger
LANGUAGE plpgsql SECURITY DEFINER SET search_path = pg_catalog, pg_temp AS $fn$
DECLARE
    schema_name text := (SELECT n.nspname FROM pg_catalog.pg_extension e JOIN pg_catalog.pg_namespace n ON n.oid OPERATOR(pg_catalog.=) e.extnamespace
                          WHERE e.extname OPERATOR(pg_catalog.=) 'laser2vec'::pg_catalog.name);
BEGIN
    IF schema_name IS NULL THEN
        RETURN;  -- the extension itself is being dropped
    END IF;
    EXECUTE pg_catalog.format(
        'DELETE FROM %I.l2v_collections WHERE collection::pg_catalog.oid OPERATOR(pg_catalog.=) ANY (
             SELECT d.objid FROM pg_catalog.pg_event_trigger_dropped_objects() d
              WHERE d.classid OPERATOR(pg_catalog.=) ''pg_catalog.pg_class''::pg_catalog.regclass::pg_catalog.oid
                AND d.objsubid OPERATOR(pg_catalog.=) 0)', schema_name);
END
$fn$;
REVOKE ALL ON FUNCTION l2v_forget_dropped_collections() FROM PUBLIC;
CREATE EVENT TRIGGER l2v_forget_dropped_collections ON sql_drop EXECUTE FUNCTION l2v_forget_dropped_collections();

DELETE FROM l2v_collections c
 WHERE NOT EXISTS (SELECT 1 FROM pg_catalog.pg_class r WHERE r.oid OPERATOR(pg_catalog.=) c.collection::pg_catalog.oid);

-- Models side by side (the 0.3.0 library: src/model.rs).
-- src/functions.rs:82
-- laser2vec::functions::l2v_encode
-- requires:
--   l2v_embedding_type
CREATE  FUNCTION "l2v_encode"(
	"ranges" real[], /* :: std :: option :: Option < pgrx :: datum :: Array < '_, f32 > > */
	"angle_min" real, /* Option < f32 > */
	"angle_increment" real, /* Option < f32 > */
	"first_beam" INT, /* Option < i32 > */
	"last_beam" INT, /* Option < i32 > */
	"range_max" real, /* Option < f32 > */
	"model" TEXT /* Option < & str > */
) RETURNS l2v_embedding /* L2vEmbedding */
IMMUTABLE PARALLEL SAFE  
LANGUAGE c /* Rust */
AS 'MODULE_PATHNAME', 'l2v_encode_window_with_model_wrapper';


-- src/functions.rs:56
-- laser2vec::functions::l2v_encode
-- requires:
--   l2v_embedding_type
CREATE  FUNCTION "l2v_encode"(
	"ranges" real[], /* :: std :: option :: Option < pgrx :: datum :: Array < '_, f32 > > */
	"angle_min" real, /* Option < f32 > */
	"angle_increment" real, /* Option < f32 > */
	"range_max" real, /* Option < f32 > */
	"model" TEXT /* Option < & str > */
) RETURNS l2v_embedding /* L2vEmbedding */
IMMUTABLE PARALLEL SAFE  
LANGUAGE c /* Rust */
AS 'MODULE_PATHNAME', 'l2v_encode_with_model_wrapper';


-- src/functions.rs:153
-- laser2vec::functions::l2v_models
CREATE  FUNCTION "l2v_models"() RETURNS TABLE (
	"model_id" TEXT,  /* String */
	"source" TEXT,  /* String */
	"in_use" bool,  /* bool */
	"manifest" jsonb  /* pgrx :: JsonB */
)
STRICT VOLATILE PARALLEL SAFE
LANGUAGE c /* Rust */
AS 'MODULE_PATHNAME', 'l2v_models_wrapper';


-- src/functions.rs:116
-- laser2vec::functions::l2v_similarity
-- requires:
--   l2v_embedding_type
CREATE  FUNCTION "l2v_similarity"(
	"a" l2v_embedding, /* L2vEmbedding */
	"b" l2v_embedding, /* L2vEmbedding */
	"model" TEXT /* & str */
) RETURNS real /* f32 */
IMMUTABLE STRICT PARALLEL SAFE  
LANGUAGE c /* Rust */
AS 'MODULE_PATHNAME', 'l2v_similarity_with_model_wrapper';


ALTER FUNCTION l2v_encode(real[], real, real, real) STABLE;
ALTER FUNCTION l2v_encode(real[], real, real, integer, integer, real) STABLE;
ALTER FUNCTION l2v_similarity(l2v_embedding, l2v_embedding) STABLE;
ALTER FUNCTION l2v_similarity_distance(l2v_embedding, l2v_embedding) STABLE;

-- The planner support function that refuses scoring a collection with another model than
-- its own (src/model_check.rs).
CREATE FUNCTION l2v_similarity_support(internal) RETURNS internal
    LANGUAGE c STRICT AS 'MODULE_PATHNAME', 'l2v_similarity_support';
ALTER FUNCTION l2v_similarity_distance(l2v_embedding, l2v_embedding) SUPPORT l2v_similarity_support;
ALTER FUNCTION l2v_similarity(l2v_embedding, l2v_embedding) SUPPORT l2v_similarity_support;
