//! In-database tests (`cargo pgrx test pg15`): what needs a backend and the shipped model —
//! parity with PyTorch, and a sanity check of the learned similarity on real scans.

use pgrx::prelude::*;

fn repo() -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn data_dir() -> Option<std::path::PathBuf> {
    let d = std::env::var_os("L2V_DATA_DIR").map(std::path::PathBuf::from).unwrap_or_else(|| repo().join("../shared/data"));
    d.join("carmen-corrected").is_dir().then_some(d)
}

fn encode_sql(ranges: &[f32], angle_min: f32, inc: f32, range_max: f32, window: Option<(i32, i32)>) -> Vec<f32> {
    let r = ranges.to_vec();
    let q = match window {
        Some((f, l)) => Spi::get_one_with_args::<Vec<f32>>(
            "SELECT l2v_encode($1, $2, $3, $4, $5, $6)::real[]",
            &[r.into(), angle_min.into(), inc.into(), f.into(), l.into(), range_max.into()],
        ),
        None => Spi::get_one_with_args::<Vec<f32>>(
            "SELECT l2v_encode($1, $2, $3, $4)::real[]",
            &[r.into(), angle_min.into(), inc.into(), range_max.into()],
        ),
    };
    q.expect("l2v_encode runs").expect("not null")
}

fn similarity_sql(a: &[f32], b: &[f32]) -> f32 {
    Spi::get_one_with_args::<f32>("SELECT l2v_similarity($1::l2v_embedding, $2::l2v_embedding)", &[a.to_vec().into(), b.to_vec().into()])
        .expect("l2v_similarity runs")
        .expect("not null")
}

/// A registered collection `table` (id bigint, embedding l2v_embedding) holding the rows of
/// `rows` (a SELECT of id, embedding), analyzed.
fn collection(table: &str, rows: &str) {
    Spi::run(&format!(
        "CREATE TABLE {table} (id bigint, embedding l2v_embedding); INSERT INTO {table} {rows}; \
         ANALYZE {table}; SELECT l2v_register_collection('{table}')"
    ))
    .unwrap();
}

/// The query of `l2v_topk`'s answer for the embedding of row 5 of `table`, k = 20.
fn topk_of_row_5_sql(table: &str) -> String {
    format!(
        "SELECT string_agg(id || ':' || similarity, ',' ORDER BY similarity DESC, id) \
           FROM l2v_topk((SELECT embedding FROM {table} WHERE id = 5), 20, '{table}')"
    )
}

/// How the last `l2v_topk` call read its collection (l2v_last_scan_stats()'s "read").
fn last_read() -> Option<String> {
    Spi::get_one::<String>("SELECT l2v_last_scan_stats()->>'read'").unwrap()
}

/// That answer: "id:similarity,…".
fn topk_of_row_5(table: &str) -> String {
    Spi::get_one::<String>(&topk_of_row_5_sql(table)).unwrap().unwrap()
}

#[pg_schema]
mod tests {
    use super::*;

    #[pg_test]
    fn embedding_is_128_bytes() {
        let n = Spi::get_one::<i32>("SELECT pg_column_size(array_fill(1::real, ARRAY[32])::l2v_embedding)").unwrap();
        assert_eq!(n, Some(128));
    }

    /// `l2v_encode` and `l2v_similarity` reproduce PyTorch (models/reference.json, written
    /// by the training code) within 1e-4.
    #[pg_test]
    fn reproduces_pytorch_outputs() {
        // Compiled in: the backend (another OS user) need not be able to read the checkout.
        let r: serde_json::Value = serde_json::from_slice(include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/models/reference.json"))).unwrap();
        let scans = r["scans"].as_array().unwrap();
        let mut embs = Vec::new();
        for s in scans {
            let ranges: Vec<f32> = serde_json::from_value(s["ranges"].clone()).unwrap();
            let (first, last) = (s["first_beam"].as_i64().unwrap() as i32, s["last_beam"].as_i64().unwrap() as i32);
            let window = (first != 0 || last as usize != ranges.len() - 1).then_some((first, last));
            let got = encode_sql(
                &ranges,
                s["angle_min"].as_f64().unwrap() as f32,
                s["angle_increment"].as_f64().unwrap() as f32,
                s["range_max"].as_f64().unwrap() as f32,
                window,
            );
            let want: Vec<f32> = serde_json::from_value(s["embedding"].clone()).unwrap();
            let err = got.iter().zip(want.iter()).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(err < 1e-4, "{}: max |l2v_encode - PyTorch| = {err}", s["source"]);
            embs.push(got);
        }
        for p in r["pairs"].as_array().unwrap() {
            let (a, b) = (p["a"].as_u64().unwrap() as usize, p["b"].as_u64().unwrap() as usize);
            let got = similarity_sql(&embs[a], &embs[b]);
            let want = p["similarity"].as_f64().unwrap() as f32;
            assert!((got - want).abs() < 1e-4, "pair {a},{b}: {got} vs PyTorch {want}");
        }
    }

    /// Sanity, not a tuned threshold: on average over many real scans, a scan is more similar
    /// to itself than to scans of another building.
    #[pg_test]
    fn real_scans_are_most_similar_to_themselves() {
        let Some(dir) = data_dir() else {
            eprintln!("SKIP real_scans_are_most_similar_to_themselves: no shared data (set L2V_DATA_DIR)");
            return;
        };
        use l2v_core::readers::carmen::{read, Format};
        let load = |name: &str| -> Vec<Vec<f32>> {
            let scans = read(&dir.join("carmen-corrected").join(name), Format::Carmen).expect("real log reads");
            scans
                .iter()
                .step_by(scans.len() / 40)
                .take(40)
                .map(|s| encode_sql(&s.scan.ranges, s.scan.angle_min as f32, s.scan.angle_increment as f32, s.scan.range_max as f32, None))
                .collect()
        };
        let a = load("intel-corrected.log.gz");
        let b = load("aces-corrected.log.gz");
        let (mut same, mut other) = (0f64, 0f64);
        for (i, e) in a.iter().enumerate() {
            same += similarity_sql(e, e) as f64;
            other += similarity_sql(e, &b[i % b.len()]) as f64;
        }
        let n = a.len() as f64;
        assert!(same / n > other / n, "mean self-similarity {} <= mean cross-building similarity {}", same / n, other / n);
    }

    /// `l2v_topk` in the leader of a parallel plan, in a transaction that has a transaction
    /// id (here the CREATE TABLE; in the field a `CREATE TABLE AS`): its internal queries
    /// must run read-only, since a read-write SPI statement increments the command counter,
    /// which parallel mode refuses ("cannot start commands during a parallel operation").
    /// With and without an `l2v` index; the answers equal those of a serial plan.
    #[pg_test]
    fn topk_in_parallel_mode_with_a_transaction_id() {
        collection("par_scans", "SELECT i, array_fill(((i % 17) / 17.0)::real, ARRAY[32])::l2v_embedding FROM generate_series(1, 300) i");
        let serial = topk_of_row_5("par_scans");
        Spi::run(
            "SET LOCAL max_parallel_workers_per_gather = 2; SET LOCAL parallel_setup_cost = 0; \
             SET LOCAL parallel_tuple_cost = 0; SET LOCAL min_parallel_table_scan_size = 0",
        )
        .unwrap();
        let plan_text: Vec<String> = Spi::connect(|c| {
            c.select(&format!("EXPLAIN (COSTS OFF) {}", topk_of_row_5_sql("par_scans")), None, &[]).unwrap().map(|r| r.get::<String>(1).unwrap().unwrap()).collect()
        });
        assert!(plan_text.iter().any(|l| l.contains("Gather")), "the test needs a parallel plan: {plan_text:?}");
        assert_eq!(topk_of_row_5("par_scans"), serial, "no index");
        Spi::run("CREATE TEMP TABLE par_a AS SELECT * FROM l2v_topk((SELECT embedding FROM par_scans WHERE id = 5), 20, 'par_scans')").unwrap();
        assert_eq!(Spi::get_one::<i64>("SELECT count(*) FROM par_a").unwrap(), Some(20));
        Spi::run("CREATE INDEX ON par_scans USING l2v (embedding)").unwrap();
        assert_eq!(topk_of_row_5("par_scans"), serial, "through the index");
        Spi::run("CREATE TEMP TABLE par_b AS SELECT * FROM l2v_topk((SELECT embedding FROM par_scans WHERE id = 5), 20, 'par_scans')").unwrap();
        assert_eq!(Spi::get_one::<i64>("SELECT count(*) FROM par_b").unwrap(), Some(20));
    }

    /// `l2v_topk` on an indexed collection reads the index's ordered scan: its cursor (no
    /// LIMIT) was planned as a sort of the whole table, which reads and scores every row
    /// before the first comes out (issue 12: 25–56 ms against 9–15 ms without an index).
    /// The scan stats are only set by an index scan; the answer equals the sequential one.
    #[pg_test]
    fn topk_uses_the_index_ordered_scan() {
        collection(
            "idx_scans",
            "SELECT i, array_agg((sin(i * 12.9898 + d * 78.233) * 0.8)::real ORDER BY d)::l2v_embedding \
               FROM generate_series(1, 5000) i, generate_series(1, 32) d GROUP BY i",
        );
        assert_eq!(Spi::get_one::<pgrx::JsonB>("SELECT l2v_last_scan_stats()").unwrap().map(|j| j.0), None, "no scan yet");
        let linear = topk_of_row_5("idx_scans");
        assert_eq!(last_read().as_deref(), Some("table"), "without an index every row is read");
        Spi::run("CREATE INDEX ON idx_scans USING l2v (embedding)").unwrap();
        assert_eq!(topk_of_row_5("idx_scans"), linear, "through the index");
        assert_eq!(last_read().as_deref(), Some("index"));
        let returned = Spi::get_one::<i64>("SELECT (l2v_last_scan_stats()->>'rows_returned')::int8").unwrap();
        assert!(returned.is_some_and(|n| (20..5000).contains(&n)), "l2v_topk did not read the l2v index's ordered scan (stats {returned:?})");
    }

    /// The direct read (src/direct_read.rs: the index's ordered scan called directly, or
    /// every row through the table access method) gives exactly the answers of the read
    /// through SQL (`l2v.topk_direct_read = off`, the path before it): ids, similarity bits
    /// and ties, for k = 1, 200 and more than the rows, without and with an index, after
    /// deletes and updates in the same transaction, with NULL ids and embeddings, exact
    /// duplicates (ties broken by id) and an integer id column. l2v_last_scan_stats() says
    /// which read each call took. (VACUUM runs outside a transaction: tests/regress
    /// 13_direct_read.sql.)
    #[pg_test]
    fn topk_direct_read_gives_the_sql_answers() {
        Spi::run(
            "CREATE TABLE dr (pad text, id bigint, embedding l2v_embedding); \
             INSERT INTO dr SELECT repeat('x', i % 50), i, array_agg((sin((i % 3000) * 12.9898 + d * 78.233) * 0.8 + (i / 3000) * 1e-7)::real ORDER BY d)::l2v_embedding \
               FROM generate_series(1, 12000) i, generate_series(1, 32) d GROUP BY i; \
             INSERT INTO dr SELECT 'dup', id + 100000, embedding FROM dr WHERE id % 97 = 0; \
             INSERT INTO dr VALUES ('no id', NULL, (SELECT embedding FROM dr WHERE id = 5)), ('no embedding', 999999, NULL); \
             ANALYZE dr; SELECT l2v_register_collection('dr')",
        )
        .unwrap();
        let answer = |q: i64, k: i32, direct: bool| {
            Spi::run(&format!("SET l2v.topk_direct_read = {direct}")).unwrap();
            let a = Spi::get_one::<String>(&format!(
                "SELECT string_agg(id || ':' || similarity, ',' ORDER BY similarity DESC, id) \
                   FROM l2v_topk((SELECT embedding FROM dr WHERE id = {q}), {k}, 'dr')"
            ))
            .unwrap()
            .unwrap();
            (a, last_read().unwrap_or_default())
        };
        let compare = |what: &str, reads: (&str, &str)| {
            for (q, k) in [(1, 1), (1, 200), (97, 200), (2222, 20_000), (3001, 30)] {
                let (direct, read) = answer(q, k, true);
                let (sql, sql_read) = answer(q, k, false);
                assert_eq!(direct, sql, "{what}: query row {q}, k {k}");
                assert_eq!((read.as_str(), sql_read.as_str()), reads, "{what}: how l2v_topk read");
                let n = Spi::get_one::<i64>("SELECT count(*) FROM dr WHERE id IS NOT NULL AND embedding IS NOT NULL").unwrap().unwrap();
                assert_eq!(direct.split(',').count() as i64, n.min(k as i64), "{what}: k {k}");
            }
        };
        compare("no index", ("table", "sql"));
        Spi::run("DELETE FROM dr WHERE id % 7 = 0; UPDATE dr SET embedding = (SELECT embedding FROM dr WHERE id = 5) WHERE id % 11 = 0").unwrap();
        compare("no index, after deletes and updates", ("table", "sql"));
        Spi::run("CREATE INDEX ON dr USING l2v (embedding); SET enable_seqscan = off").unwrap();
        compare("index", ("index", "sql-index"));
        Spi::run("DELETE FROM dr WHERE id % 5 = 0; UPDATE dr SET embedding = (SELECT embedding FROM dr WHERE id = 97) WHERE id % 13 = 0").unwrap();
        compare("index, after deletes and updates", ("index", "sql-index"));
        Spi::run("RESET enable_seqscan; RESET l2v.topk_direct_read").unwrap();
        // an integer id column, read directly
        collection("dr_int", "SELECT id::int, embedding FROM dr WHERE id < 50000");
        Spi::run("ALTER TABLE dr_int ALTER COLUMN id TYPE integer").unwrap();
        let int_direct = Spi::get_one::<String>("SELECT string_agg(id || ':' || similarity, ',' ORDER BY similarity DESC, id) FROM l2v_topk((SELECT embedding FROM dr WHERE id = 1), 50, 'dr_int')").unwrap();
        assert_eq!(last_read().as_deref(), Some("table"));
        Spi::run("SET l2v.topk_direct_read = off").unwrap();
        let int_sql = Spi::get_one::<String>("SELECT string_agg(id || ':' || similarity, ',' ORDER BY similarity DESC, id) FROM l2v_topk((SELECT embedding FROM dr WHERE id = 1), 50, 'dr_int')").unwrap();
        assert_eq!(int_direct, int_sql, "integer ids");
        Spi::run("RESET l2v.topk_direct_read").unwrap();
    }

    /// Every way `l2v_topk` reads leaves l2v_last_scan_stats() set, saying which.
    #[pg_test]
    fn topk_reports_every_read() {
        collection("rep", "SELECT i, array_fill(((i % 17) / 17.0)::real, ARRAY[32])::l2v_embedding FROM generate_series(1, 300) i");
        let run = |sql: &str| {
            Spi::get_one::<i64>(&format!("SELECT count(*) FROM l2v_topk((SELECT embedding FROM rep WHERE id = 5), 10, 'rep'){sql}")).unwrap();
            let rows = Spi::get_one::<i64>("SELECT (l2v_last_scan_stats()->>'rows_scored')::int8").unwrap();
            (last_read(), rows)
        };
        assert_eq!(run(""), (Some("table".into()), Some(300)));
        Spi::run("SET l2v.topk_direct_read = off").unwrap();
        assert_eq!(run(""), (Some("sql".into()), Some(300)));
        Spi::run("RESET l2v.topk_direct_read; CREATE INDEX ON rep USING l2v (embedding)").unwrap();
        let (read, scored) = run("");
        assert_eq!(read.as_deref(), Some("index"));
        assert!(scored.is_some_and(|n| n > 0));
        Spi::run("SET l2v.topk_direct_read = off").unwrap();
        assert_eq!(run("").0.as_deref(), Some("sql-index"));
        Spi::run("RESET l2v.topk_direct_read").unwrap();
        // inheritance: a SELECT reads the children too, so only SQL reads it
        Spi::run("CREATE TABLE rep_child () INHERITS (rep); INSERT INTO rep_child SELECT 1000 + id, embedding FROM rep WHERE id <= 3 ORDER BY id").unwrap();
        let (read, scored) = run("");
        assert_eq!(read.as_deref(), Some("sql-index"));
        assert!(scored.is_some());
        Spi::run("DROP INDEX rep_embedding_idx").unwrap();
        assert_eq!(run(""), (Some("sql".into()), Some(303)));
    }

    /// An `l2v` index scan records the model it started with: a cursor whose FETCHes
    /// straddle a change of the session's model gets an ERROR, never rows in another model's
    /// order — another model_id (`SET l2v.model` to the bundle of release 0.3 in
    /// models/installed), or the same model_id with other similarity weights (a copy of the
    /// built-in bundle with one weight changed, under `l2v.model_dir`). Setting it to the
    /// model it already is (by id) is no change, and a cursor opened after the change is
    /// checked against the index's own model when it starts.
    #[pg_test]
    fn index_scan_refuses_a_model_changed_between_fetches() {
        let built_in = Spi::get_one::<String>("SELECT model_id FROM l2v_models() WHERE source = 'built-in'").unwrap().unwrap();
        // The same model_id, other weights: the first bias of the similarity MLP nudged.
        let dir = std::env::temp_dir().join(format!("l2v-fingerprint-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut sim: serde_json::Value = serde_json::from_slice(&std::fs::read(repo().join("models/similarity.json")).unwrap()).unwrap();
        let b = &mut sim["layers"][0]["bias"][0];
        *b = serde_json::json!(b.as_f64().unwrap() + 0.25);
        let sim = serde_json::to_vec(&sim).unwrap();
        let mut man: serde_json::Value = serde_json::from_slice(&std::fs::read(repo().join("models/manifest.json")).unwrap()).unwrap();
        man["files"]["similarity"]["sha256"] = serde_json::json!(l2v_core::util::sha256_hex(&sim));
        std::fs::write(dir.join("similarity.json"), &sim).unwrap();
        std::fs::write(dir.join("manifest.json"), serde_json::to_vec(&man).unwrap()).unwrap();
        let enc = man["files"]["encoder"]["path"].as_str().unwrap().to_owned();
        std::fs::copy(repo().join("models").join(&enc), dir.join(&enc)).unwrap();
        Spi::run(
            "CREATE TABLE fp (id bigint, embedding l2v_embedding); \
             INSERT INTO fp SELECT i, array_agg((sin(i * 12.9898 + d * 78.233) * 0.8)::real ORDER BY d)::l2v_embedding \
               FROM generate_series(1, 600) i, generate_series(1, 32) d GROUP BY i; \
             CREATE INDEX fp_l2v ON fp USING l2v (embedding); ANALYZE fp; \
             SET LOCAL enable_seqscan = off; SET LOCAL enable_sort = off",
        )
        .unwrap();
        // Opens a cursor over the index, FETCHes a row, sets `setting` to `value`, FETCHes
        // again: 'ok' or the ERROR's SQLSTATE and message; the setting is restored.
        Spi::run(
            r#"CREATE FUNCTION fp_fetch(setting text, value text) RETURNS text LANGUAGE plpgsql AS $$
            DECLARE c refcursor; r record; old text := current_setting(setting); st text; msg text;
            BEGIN
              OPEN c FOR SELECT id FROM fp ORDER BY embedding <~> (SELECT embedding FROM fp WHERE id = 3);
              FETCH c INTO r;
              IF r.id IS NULL THEN RETURN 'no first row'; END IF;
              PERFORM set_config(setting, value, true);
              BEGIN
                FETCH c INTO r;
                FETCH c INTO r;
                st := 'ok';
              EXCEPTION WHEN OTHERS THEN
                GET STACKED DIAGNOSTICS st = RETURNED_SQLSTATE, msg = MESSAGE_TEXT;
                st := st || ' ' || msg;
              END;
              PERFORM set_config(setting, old, true);
              RETURN st;
            END $$"#,
        )
        .unwrap();
        let plan: Vec<String> = Spi::connect(|c| {
            c.select("EXPLAIN (COSTS OFF) SELECT id FROM fp ORDER BY embedding <~> (SELECT embedding FROM fp WHERE id = 3)", None, &[])
                .unwrap()
                .map(|r| r.get::<String>(1).unwrap().unwrap())
                .collect()
        });
        assert!(plan.iter().any(|l| l.contains("fp_l2v")), "the test needs the index scan: {plan:?}");
        let fetch = |setting: &str, value: &str| {
            Spi::get_one_with_args::<String>("SELECT fp_fetch($1, $2)", &[setting.into(), value.into()]).unwrap().unwrap()
        };
        assert_eq!(fetch("l2v.model", &built_in), "ok", "the same model, named by id");
        Spi::run(&format!("SET LOCAL l2v.model_path = '{}'", repo().join("models/installed").display())).unwrap();
        let other = fetch("l2v.model", "02c400d0065c8e39");
        assert!(
            other.starts_with("55000 the scan of l2v index \"fp_l2v\" started with model ") && other.contains("model is now 02c400d0065c8e39"),
            "another model_id: {other}"
        );
        let reweighted = fetch("l2v.model_dir", &dir.display().to_string());
        assert!(
            reweighted.starts_with(&format!("55000 the scan of l2v index \"fp_l2v\" started with model {built_in} (similarity sha256 "))
                && reweighted.contains(&format!("model is now {built_in} (similarity sha256 {})", l2v_core::util::sha256_hex(&sim))),
            "the same model_id with other weights: {reweighted}"
        );
        assert_eq!(fetch("l2v.model", &built_in), "ok", "the settings were restored");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// l2v_similarity keeps the last query's preparation (an index scan's ORDER BY evaluates
    /// the operator for every row returned): a call with the same query bits under another
    /// model, or another query under the same model, still gives that model's exact score.
    #[pg_test]
    fn the_kept_query_preparation_is_never_another_models() {
        Spi::run(&format!("SET LOCAL l2v.model_path = '{}'", repo().join("models/installed").display())).unwrap();
        let emb = |seed: u32| format!("(SELECT array_agg((sin({seed} * 12.9898 + d * 78.233) * 0.8)::real ORDER BY d)::l2v_embedding FROM generate_series(1, 32) d)");
        let sql_sim = |q: u32, v: u32, model: Option<&str>| -> f32 {
            let m = model.map(|m| format!(", '{m}'")).unwrap_or_default();
            Spi::get_one::<f32>(&format!("SELECT l2v_similarity({}, {}{m})", emb(q), emb(v))).unwrap().unwrap()
        };
        let embedding = |seed: u32| Spi::get_one::<crate::types::L2vEmbedding>(&format!("SELECT {}", emb(seed))).unwrap().unwrap().0;
        let truth = |q: u32, v: u32, model: &str| crate::model::get(model).borrow().bundle.similarity.similarity(&embedding(q), &embedding(v));
        let built_in = crate::model::current_id();
        let other = "02c400d0065c8e39";
        assert_ne!(truth(1, 2, &built_in), truth(1, 2, other), "the two models differ on this pair");
        for (q, v, model) in [(1, 2, None), (1, 2, Some(other)), (1, 2, None), (1, 3, None), (4, 3, Some(other)), (4, 3, Some(other)), (4, 5, None), (4, 5, Some(other))] {
            let want = truth(q, v, model.unwrap_or(&built_in));
            assert_eq!(sql_sim(q, v, model).to_bits(), want.to_bits(), "query {q}, row {v}, model {model:?}");
        }
    }

    /// A registered collection of `rows` pseudo-random embeddings (`sin` hashes of the row
    /// modulo `period`, times `amplitude`; a tiny step per period keeps repeats distinct).
    fn wavy_collection(table: &str, rows: usize, period: usize, amplitude: f64) {
        collection(
            table,
            &format!(
                "SELECT i, array_agg((sin((i % {period}) * 12.9898 + d * 78.233) * {amplitude} + (i / {period}) * 1e-6)::real ORDER BY d)::l2v_embedding \
                   FROM generate_series(1, {rows}) i, generate_series(1, 32) d GROUP BY i"
            ),
        );
    }

    /// The top 200 of row 5 of `table`: `l2v_topk`'s `id:score` list, and the ids of
    /// `ORDER BY embedding <~> … LIMIT 200`.
    fn top200_of_row_5(table: &str) -> (impl Fn() -> String + '_, impl Fn() -> String + '_) {
        let topk = move || Spi::get_one::<String>(&topk_of_row_5_sql(table).replace(", 20,", ", 200,")).unwrap().unwrap();
        let ordered = move || {
            Spi::get_one::<String>(&format!(
                "SELECT string_agg(id::text, ',' ORDER BY n) FROM (SELECT id, row_number() OVER () AS n FROM \
                   (SELECT id FROM {table} ORDER BY embedding <~> (SELECT embedding FROM {table} WHERE id = 5) LIMIT 200) s) s"
            ))
            .unwrap()
            .unwrap()
        };
        (topk, ordered)
    }

    /// The last statement read through the l2v index: `l2v_topk` reports `"read": "index"`
    /// (`by_topk`), an `ORDER BY … <~>` plan only the index scan's counts (no `"read"`, leaves
    /// counted); `l2v_topk` without its index would say `"table"`.
    fn assert_read_was_index_scan(by_topk: bool) {
        let read = Spi::get_one::<String>("SELECT l2v_last_scan_stats()->>'read'").unwrap();
        let leaves = Spi::get_one::<i64>("SELECT (l2v_last_scan_stats()->>'leaves_total')::int8").unwrap();
        if by_topk {
            assert_eq!(read.as_deref(), Some("index"), "l2v_topk did not read through the index");
        } else {
            assert_eq!(read, None, "the last statement was l2v_topk, not the ORDER BY");
        }
        assert!(leaves.unwrap_or(0) > 0, "no index leaves were counted: {leaves:?}");
    }

    /// `l2v.threads` changes only the speed: `l2v_topk` (without and with an index) and the
    /// index's `ORDER BY … LIMIT` give the same ids and scores on 1, 2 and 3 threads, and
    /// with and without the index. 30,000 rows: enough for every thread to get a share.
    #[pg_test]
    fn answers_do_not_depend_on_l2v_threads() {
        wavy_collection("thr_scans", 30000, 9000, 0.8);
        let (topk, ordered) = top200_of_row_5("thr_scans");
        Spi::run("SET l2v.threads = 1").unwrap();
        let linear = topk();
        assert_eq!(linear.split(',').count(), 200);
        for t in [2, 3] {
            Spi::run(&format!("SET l2v.threads = {t}")).unwrap();
            assert_eq!(topk(), linear, "no index, {t} threads");
        }
        Spi::run("CREATE INDEX ON thr_scans USING l2v (embedding); SET enable_seqscan = off; SET enable_sort = off").unwrap();
        let ids: String = linear.split(',').map(|p| p.split(':').next().unwrap()).collect::<Vec<_>>().join(",");
        for t in [1, 2, 3] {
            Spi::run(&format!("SET l2v.threads = {t}")).unwrap();
            assert_eq!(topk(), linear, "l2v_topk through the index, {t} threads");
            assert_read_was_index_scan(true);
            assert_eq!(ordered(), ids, "ORDER BY through the index, {t} threads");
            assert_read_was_index_scan(false);
        }
        Spi::run("RESET l2v.threads; RESET enable_seqscan; RESET enable_sort").unwrap();
    }

    /// `l2v.cascade` changes no answer: `l2v_topk` (no index, then through the index) and the
    /// index's `ORDER BY … LIMIT` give the same ids and scores with it on and off, on the
    /// default kernel and on fp32 (the built-in model's head is monotone, so it runs).
    #[pg_test]
    fn answers_do_not_depend_on_l2v_cascade() {
        wavy_collection("cas_scans", 20000, 7000, 1.5);
        let (topk, ordered) = top200_of_row_5("cas_scans");
        Spi::run("SET l2v.cascade = off").unwrap();
        let want = topk();
        assert_eq!(want.split(',').count(), 200);
        let settings = ["SET l2v.kernel = 'auto'; SET l2v.cascade = on", "SET l2v.kernel = 'f32-avx512'; SET l2v.cascade = on", "SET l2v.kernel = 'f32-avx512'; SET l2v.cascade = off"];
        for set in settings {
            Spi::run(set).unwrap();
            assert_eq!(topk(), want, "no index, {set}");
        }
        Spi::run("CREATE INDEX ON cas_scans USING l2v (embedding); SET enable_seqscan = off; SET enable_sort = off").unwrap();
        let ids: String = want.split(',').map(|p| p.split(':').next().unwrap()).collect::<Vec<_>>().join(",");
        for set in ["RESET l2v.kernel; SET l2v.cascade = off", settings[0], settings[1], settings[2]] {
            Spi::run(set).unwrap();
            assert_eq!(topk(), want, "l2v_topk through the index, {set}");
            assert_read_was_index_scan(true);
            assert_eq!(ordered(), ids, "ORDER BY through the index, {set}");
            assert_read_was_index_scan(false);
        }
        Spi::run("RESET l2v.cascade; RESET l2v.kernel; RESET enable_seqscan; RESET enable_sort").unwrap();
    }
}
