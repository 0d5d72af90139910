-- Model versions and training runs.
-- A version's files (config.json, weights.bpk, trunk.onnx, mask.onnx, train.json, data.json,
-- train_log.jsonl) live in DATA/models/<id>/; the row is written after they are durable.

CREATE TABLE model_versions (
    id              INTEGER PRIMARY KEY AUTOINCREMENT,
    -- 'upload' (POST /models), 'cli' (serve --model), 'training' (the scheduler)
    source          TEXT NOT NULL CHECK (source IN ('upload', 'cli', 'training')),
    parent_id       INTEGER REFERENCES model_versions(id),
    created_at_ms   INTEGER NOT NULL,
    -- directory name under DATA/models/
    dir             TEXT NOT NULL UNIQUE,
    -- the network config.json (JSON)
    config_json     TEXT NOT NULL,
    -- labelled interactions the training data held (NULL for uploads)
    interactions_seen INTEGER,
    -- {"examples":…, "positives":…} and similar counts of what training drew from
    data_json       TEXT,
    -- evaluation and validation results, JSON object (may grow)
    metrics_json    TEXT NOT NULL DEFAULT '{}',
    -- sha256 of trunk.onnx + mask.onnx, to recognise a re-upload
    onnx_sha256     TEXT NOT NULL
);

-- At most one row: the version being served.
CREATE TABLE active_model (
    singleton     INTEGER PRIMARY KEY CHECK (singleton = 1),
    version_id    INTEGER NOT NULL REFERENCES model_versions(id),
    activated_at_ms INTEGER NOT NULL
);

CREATE TABLE training_runs (
    id              INTEGER PRIMARY KEY AUTOINCREMENT,
    -- running → (succeeded | rejected | failed)
    state           TEXT NOT NULL CHECK (state IN ('running', 'succeeded', 'rejected', 'failed')),
    started_at_ms   INTEGER NOT NULL,
    finished_at_ms  INTEGER,
    parent_id       INTEGER REFERENCES model_versions(id),
    result_id       INTEGER REFERENCES model_versions(id),
    -- labelled interactions up to and including this id were in the data
    upto_interaction INTEGER NOT NULL,
    examples        INTEGER NOT NULL,
    positives       INTEGER NOT NULL,
    steps           INTEGER NOT NULL,
    loss            TEXT NOT NULL,
    -- final losses, seconds, validation AP … (JSON object)
    metrics_json    TEXT NOT NULL DEFAULT '{}',
    message         TEXT
);
