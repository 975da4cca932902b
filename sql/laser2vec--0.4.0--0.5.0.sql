-- laser2vec 0.4.0 -> 0.5.0
--
-- = on l2v_embedding is marked HASHES and MERGES (as a fresh 0.5.0 install creates it,
-- src/types.rs): hash joins, merge joins and hashed IN/= ANY on embeddings. Sound because
-- l2v_embedding_hash agrees with = (-0 and 0 hash alike, NaN cannot be stored) and = is the
-- equality of the btree class l2v_embedding_btree_ops, whose order is total and consistent
-- with it (both added in 0.4.0).
--
-- PostgreSQL 15's ALTER OPERATOR cannot set HASHES or MERGES (16 cannot either), and dropping
-- and re-creating = would drop both operator classes and every index and constraint built on
-- them; so the flags are set in pg_operator, which only a superuser may change.
DO $$
BEGIN
    IF NOT pg_catalog.current_setting('is_superuser')::boolean THEN
        RAISE EXCEPTION 'laser2vec 0.5.0 marks = on l2v_embedding as HASHES and MERGES in pg_catalog.pg_operator, which only a superuser may change'
            USING ERRCODE = 'insufficient_privilege',
                  HINT = 'Run ALTER EXTENSION laser2vec UPDATE as a superuser; nothing was changed.';
    END IF;
END
$$;
UPDATE pg_catalog.pg_operator SET oprcanhash = true, oprcanmerge = true
 WHERE oid = '@extschema@.=(@extschema@.l2v_embedding, @extschema@.l2v_embedding)'::pg_catalog.regoperator;
