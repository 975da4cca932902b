-- Runs once when the container's database is created.
CREATE EXTENSION IF NOT EXISTS laser2vec;
SELECT l2v_model_info()->>'model_id' AS laser2vec_model;
