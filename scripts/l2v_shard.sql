-- l2v_shard: set-up helpers for a sharded laser2vec collection (docs/scale-out.md).
-- Run once on the coordinator, as a superuser, in the collection's database:
--     psql -d robots -f scripts/l2v_shard.sql
-- It is not part of the extension (it needs postgres_fdw and dblink, which laser2vec does
-- not): a schema l2v_shard with two functions.
--
--   l2v_shard.add_shard(collection, server, host, port, dbname, bound [, remote_user, password])
--       makes the shard cluster at host:port/dbname a partition of the coordinator's
--       partitioned, registered collection: a postgres_fdw server that ships laser2vec's
--       operators (extensions 'laser2vec'), is async_capable, and pins every remote session
--       to the collection's model (options '-c l2v.model=ID'); a user mapping; on the shard
--       the extension, a table with the collection's columns, its l2v index and its
--       registration with the same model; then the foreign partition FOR VALUES bound.
--   l2v_shard.check_models(collection)
--       every foreign partition's shard, asked in a session like postgres_fdw's: the model
--       it scores with, the model its table is registered with, that the model is
--       installed. A mismatch or an unreachable shard is an ERROR naming the shard (server,
--       host:port, database): embeddings of two models are not comparable.
--
-- The extension must live in the same schema on every node (postgres_fdw names the operator
-- by the coordinator's schema: OPERATOR(public.<~>)).
CREATE EXTENSION IF NOT EXISTS postgres_fdw;
CREATE EXTENSION IF NOT EXISTS dblink;
CREATE SCHEMA IF NOT EXISTS l2v_shard;

-- postgres_fdw ships only IMMUTABLE expressions, and `<~>` is STABLE since 0.3.0 (it scores
-- with the session's l2v.model). At a coordinator every shard session is pinned to the
-- collection's model (the server option options '-c l2v.model=ID' below) and l2v_topk runs
-- under it too, so here, and only here, the operator's function is marked IMMUTABLE: then
-- ORDER BY embedding <~> q ships to each shard and runs its l2v index scan. Caveats (docs/
-- scale-out.md): at the coordinator a plan folds `<~>` of two constants, and an expression
-- index on `<~>` becomes possible (do not make one); ALTER EXTENSION laser2vec UPDATE and a
-- restore of a dump re-create the function STABLE: run this file again afterwards.
DO $do$
DECLARE s text := (SELECT n.nspname FROM pg_catalog.pg_extension e JOIN pg_catalog.pg_namespace n ON n.oid OPERATOR(pg_catalog.=) e.extnamespace
                    WHERE e.extname OPERATOR(pg_catalog.=) 'laser2vec'::pg_catalog.name);
BEGIN
    EXECUTE pg_catalog.format('ALTER FUNCTION %I.l2v_similarity_distance(%I.l2v_embedding, %I.l2v_embedding) IMMUTABLE', s, s, s);
END
$do$;

-- The registry row (model, columns) of a collection at the coordinator.
CREATE OR REPLACE FUNCTION l2v_shard.registration(collection regclass, OUT ext_schema text, OUT model_id text, OUT id_column text, OUT embedding_column text)
LANGUAGE plpgsql STABLE SET search_path = pg_catalog, pg_temp AS $fn$
BEGIN
    SELECT n.nspname INTO ext_schema FROM pg_catalog.pg_extension e JOIN pg_catalog.pg_namespace n ON n.oid OPERATOR(pg_catalog.=) e.extnamespace
     WHERE e.extname OPERATOR(pg_catalog.=) 'laser2vec'::pg_catalog.name;
    IF ext_schema IS NULL THEN
        RAISE EXCEPTION 'laser2vec is not installed in this database' USING ERRCODE = 'undefined_object';
    END IF;
    EXECUTE pg_catalog.format('SELECT c.model_id, c.id_column::pg_catalog.text, c.embedding_column::pg_catalog.text FROM %I.l2v_collections c
                                WHERE c.collection::pg_catalog.oid OPERATOR(pg_catalog.=) $1::pg_catalog.oid', ext_schema)
       INTO model_id, id_column, embedding_column USING collection;
    IF model_id IS NULL THEN
        RAISE EXCEPTION '% is not a registered collection', collection USING ERRCODE = 'undefined_object',
            HINT = pg_catalog.format('Register it at the coordinator first: SELECT l2v_register_collection(%L);', collection::pg_catalog.text);
    END IF;
END
$fn$;

CREATE OR REPLACE FUNCTION l2v_shard.add_shard(collection regclass, server name, host text, port int, dbname text, bound text,
                                               remote_user text DEFAULT CURRENT_USER, password text DEFAULT NULL)
RETURNS regclass LANGUAGE plpgsql SET search_path = pg_catalog, pg_temp AS $fn$
DECLARE
    r record;
    nsp text;
    rel text;
    cols text;
    part text;
BEGIN
    r := l2v_shard.registration(collection);
    SELECT n.nspname, c.relname INTO nsp, rel FROM pg_catalog.pg_class c JOIN pg_catalog.pg_namespace n ON n.oid OPERATOR(pg_catalog.=) c.relnamespace
     WHERE c.oid OPERATOR(pg_catalog.=) collection::pg_catalog.oid AND c.relkind OPERATOR(pg_catalog.=) 'p'::pg_catalog."char";
    IF rel IS NULL THEN
        RAISE EXCEPTION '% is not a partitioned table', collection USING ERRCODE = 'wrong_object_type',
            HINT = 'CREATE TABLE ... PARTITION BY HASH (id) (or LIST (robot)), register it, then add shards.';
    END IF;
    EXECUTE pg_catalog.format('CREATE SERVER %I FOREIGN DATA WRAPPER postgres_fdw OPTIONS (host %L, port %L, dbname %L, extensions %L, async_capable %L, use_remote_estimate %L, fdw_tuple_cost %L, fetch_size %L, options %L)',
        server, host, port::pg_catalog.text, dbname, 'laser2vec', 'true', 'true', '0.1', '200', '-c l2v.model=' OPERATOR(pg_catalog.||) r.model_id);
    EXECUTE pg_catalog.format('CREATE USER MAPPING FOR CURRENT_USER SERVER %I OPTIONS (user %L%s)', server, remote_user,
        CASE WHEN password IS NULL THEN '' ELSE pg_catalog.format(', password %L', password) END);
    -- The shard's table: the collection's columns (types qualified by format_type under the pinned path).
    SELECT pg_catalog.string_agg(pg_catalog.format('%I %s', a.attname, pg_catalog.format_type(a.atttypid, a.atttypmod)), ', ' ORDER BY a.attnum) INTO cols
      FROM pg_catalog.pg_attribute a WHERE a.attrelid OPERATOR(pg_catalog.=) collection::pg_catalog.oid AND a.attnum OPERATOR(pg_catalog.>) 0::pg_catalog.int2 AND NOT a.attisdropped;
    BEGIN
        PERFORM public.dblink_exec(server::pg_catalog.text, pg_catalog.format(
            'CREATE EXTENSION IF NOT EXISTS laser2vec SCHEMA %I; CREATE SCHEMA IF NOT EXISTS %I; CREATE TABLE IF NOT EXISTS %I.%I (%s); '
            'CREATE INDEX IF NOT EXISTS %I ON %I.%I USING l2v (%I)',
            r.ext_schema, nsp, nsp, rel, cols, rel OPERATOR(pg_catalog.||) '_l2v', nsp, rel, r.embedding_column));
        -- Registered in the pinned session (options -c l2v.model): with the collection's model.
        PERFORM public.dblink_exec(server::pg_catalog.text, pg_catalog.format(
            'DO $do$ BEGIN PERFORM %I.l2v_register_collection(%L, %L, %L); END $do$',
            r.ext_schema, pg_catalog.quote_ident(nsp) OPERATOR(pg_catalog.||) '.' OPERATOR(pg_catalog.||) pg_catalog.quote_ident(rel), r.id_column, r.embedding_column));
    EXCEPTION WHEN OTHERS THEN
        RAISE EXCEPTION 'shard "%" (%:%, database %): %', server, host, port, dbname, SQLERRM USING ERRCODE = 'connection_exception';
    END;
    part := pg_catalog.quote_ident(nsp) OPERATOR(pg_catalog.||) '.' OPERATOR(pg_catalog.||) pg_catalog.quote_ident(rel OPERATOR(pg_catalog.||) '_' OPERATOR(pg_catalog.||) server);
    EXECUTE pg_catalog.format('CREATE FOREIGN TABLE %s PARTITION OF %s %s SERVER %I OPTIONS (schema_name %L, table_name %L)',
        part, collection, bound, server, nsp, rel);
    RETURN part::pg_catalog.regclass;
END
$fn$;

CREATE OR REPLACE FUNCTION l2v_shard.check_models(collection regclass)
RETURNS TABLE (partition regclass, server name, node text, model_id text)
LANGUAGE plpgsql SET search_path = pg_catalog, pg_temp AS $fn$
DECLARE
    r record;
    p record;
    opts text[];
    remote_table text;
    session_model text;
    registered text;
    installed boolean;
    detail text;
BEGIN
    r := l2v_shard.registration(collection);
    EXECUTE pg_catalog.format('SELECT pg_catalog.count(*) OPERATOR(pg_catalog.>) 0 FROM %I.l2v_models() m WHERE m.model_id OPERATOR(pg_catalog.=) $1', r.ext_schema)
       INTO installed USING r.model_id;
    IF NOT installed THEN
        RAISE EXCEPTION 'the coordinator does not have model %, which collection % was registered with', r.model_id, collection USING ERRCODE = 'undefined_object';
    END IF;
    FOR p IN SELECT t.relid, s.srvname, s.srvoptions, ft.ftoptions
               FROM pg_catalog.pg_partition_tree(collection) t
               JOIN pg_catalog.pg_foreign_table ft ON ft.ftrelid OPERATOR(pg_catalog.=) t.relid::pg_catalog.oid
               JOIN pg_catalog.pg_foreign_server s ON s.oid OPERATOR(pg_catalog.=) ft.ftserver
              WHERE t.isleaf ORDER BY s.srvname LOOP
        node := pg_catalog.format('%s:%s, database %s',
            COALESCE((SELECT pg_catalog.substr(o, 6) FROM pg_catalog.unnest(p.srvoptions) o WHERE o LIKE 'host=%'), 'localhost'),
            COALESCE((SELECT pg_catalog.substr(o, 6) FROM pg_catalog.unnest(p.srvoptions) o WHERE o LIKE 'port=%'), '5432'),
            COALESCE((SELECT pg_catalog.substr(o, 8) FROM pg_catalog.unnest(p.srvoptions) o WHERE o LIKE 'dbname=%'), '(default)'));
        remote_table := pg_catalog.quote_ident(COALESCE((SELECT pg_catalog.substr(o, 13) FROM pg_catalog.unnest(p.ftoptions) o WHERE o LIKE 'schema_name=%'),
                                                        (SELECT n.nspname::pg_catalog.text FROM pg_catalog.pg_class c JOIN pg_catalog.pg_namespace n ON n.oid OPERATOR(pg_catalog.=) c.relnamespace WHERE c.oid OPERATOR(pg_catalog.=) p.relid::pg_catalog.oid)))
            OPERATOR(pg_catalog.||) '.' OPERATOR(pg_catalog.||)
            pg_catalog.quote_ident(COALESCE((SELECT pg_catalog.substr(o, 12) FROM pg_catalog.unnest(p.ftoptions) o WHERE o LIKE 'table_name=%'),
                                            (SELECT c.relname::pg_catalog.text FROM pg_catalog.pg_class c WHERE c.oid OPERATOR(pg_catalog.=) p.relid::pg_catalog.oid)));
        BEGIN
            -- A session like postgres_fdw's (same server options, so the same l2v.model pin).
            SELECT d.session_model, d.registered INTO session_model, registered
              FROM public.dblink(p.srvname::pg_catalog.text, pg_catalog.format(
                   'SELECT %I.l2v_model_info() OPERATOR(pg_catalog.->>) ''model_id''::pg_catalog.text, '
                   '(SELECT c.model_id FROM %I.l2v_collections c WHERE c.collection::pg_catalog.oid OPERATOR(pg_catalog.=) pg_catalog.to_regclass(%L)::pg_catalog.oid)',
                   r.ext_schema, r.ext_schema, remote_table)) AS d(session_model text, registered text);
        EXCEPTION WHEN OTHERS THEN
            GET STACKED DIAGNOSTICS detail = PG_EXCEPTION_DETAIL;
            RAISE EXCEPTION 'shard "%" (%) failed the model check: %', p.srvname, node, SQLERRM USING ERRCODE = 'connection_exception', DETAIL = detail;
        END;
        IF registered IS NULL THEN
            RAISE EXCEPTION 'shard "%" (%): table % is not a registered collection there', p.srvname, node, remote_table USING ERRCODE = 'undefined_object',
                HINT = 'Register it on the shard with the collection''s model, or add the shard with l2v_shard.add_shard().';
        END IF;
        IF session_model OPERATOR(pg_catalog.<>) r.model_id OR registered OPERATOR(pg_catalog.<>) r.model_id THEN
            RAISE EXCEPTION 'shard "%" (%) runs model % (its table % is registered with %), but collection % was registered with model %',
                p.srvname, node, session_model, remote_table, registered, collection, r.model_id USING ERRCODE = 'data_exception',
                DETAIL = 'Embeddings of two models are not comparable: a sharded collection needs the same model_id on every node.',
                HINT = 'Install the model on the shard and re-encode its table (l2v reencode), or pin the server''s sessions: ALTER SERVER ... OPTIONS (SET options ''-c l2v.model=ID'').';
        END IF;
        partition := p.relid; server := p.srvname; model_id := session_model;
        RETURN NEXT;
    END LOOP;
END
$fn$;
