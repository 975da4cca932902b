//! In-database tests of src/shards.rs (`cargo pgrx test pg15`).

use pgrx::prelude::*;

#[pg_schema]
mod tests {
    use pgrx::prelude::*;

    fn answers(table: &str, q: i64, k: i32) -> Vec<(i64, f32)> {
        let sql = format!("SELECT array_agg(id ORDER BY similarity DESC, id), array_agg(similarity ORDER BY similarity DESC, id) FROM l2v_topk((SELECT embedding FROM plain WHERE id = {q}), {k}, '{table}')");
        let (ids, sims) = Spi::get_two::<Vec<i64>, Vec<f32>>(&sql).unwrap();
        ids.unwrap().into_iter().zip(sims.unwrap()).collect()
    }

    /// `l2v_topk` of a partitioned collection (hash: balanced; list: one partition holds
    /// most rows, so its first LIMIT is often not enough and it is read again; a partition
    /// without an l2v index) equals the same rows in one table, ids and similarities.
    #[pg_test]
    fn topk_of_partitioned_collection_equals_one_table() {
        Spi::run(
            "CREATE TABLE plain (id bigint, grp int, embedding l2v_embedding);
             INSERT INTO plain SELECT i, CASE WHEN i % 10 = 0 THEN 1 ELSE 0 END,
                    (SELECT array_agg((sin(i * 12.9898 + d * 78.233) * 0.8 + sin((i / 40) * 3.1 + d))::real ORDER BY d) FROM generate_series(1, 32) d)::l2v_embedding
               FROM generate_series(1, 3000) i;
             CREATE INDEX ON plain USING l2v (embedding);
             SELECT l2v_register_collection('plain');
             CREATE TABLE hashed (id bigint, grp int, embedding l2v_embedding) PARTITION BY HASH (id);
             CREATE TABLE hashed0 PARTITION OF hashed FOR VALUES WITH (MODULUS 3, REMAINDER 0);
             CREATE TABLE hashed1 PARTITION OF hashed FOR VALUES WITH (MODULUS 3, REMAINDER 1);
             CREATE TABLE hashed2 PARTITION OF hashed FOR VALUES WITH (MODULUS 3, REMAINDER 2);
             INSERT INTO hashed SELECT * FROM plain;
             CREATE INDEX ON hashed0 USING l2v (embedding);
             CREATE INDEX ON hashed1 USING l2v (embedding);
             SELECT l2v_register_collection('hashed');
             CREATE TABLE listed (id bigint, grp int, embedding l2v_embedding) PARTITION BY LIST (grp);
             CREATE TABLE listed0 PARTITION OF listed FOR VALUES IN (0);
             CREATE TABLE listed1 PARTITION OF listed FOR VALUES IN (1);
             INSERT INTO listed SELECT * FROM plain;
             CREATE INDEX ON listed USING l2v (embedding);
             SELECT l2v_register_collection('listed');
             ANALYZE plain, hashed, listed;",
        )
        .unwrap();
        for q in [1i64, 7, 40, 333, 1000, 2021, 2999] {
            for k in [1, 5, 50, 400] {
                let want = answers("plain", q, k);
                assert_eq!(want.len(), k as usize);
                assert_eq!(answers("hashed", q, k), want, "hashed, query {q}, k {k}");
                assert_eq!(answers("listed", q, k), want, "listed, query {q}, k {k}");
            }
        }
    }
}
