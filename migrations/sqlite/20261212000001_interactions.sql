-- commonfate interaction store: robots, interactions, per-camera views, labels.
-- Blobs (images, mask PNGs) live in DATA/blobs/ named by their sha256; rows only reference
-- them, and a row is committed only after all its blobs are durable on disk.

CREATE TABLE robots (
    id            TEXT PRIMARY KEY NOT NULL,
    first_seen_ms INTEGER NOT NULL,
    last_seen_ms  INTEGER NOT NULL
);

CREATE TABLE interactions (
    id               INTEGER PRIMARY KEY AUTOINCREMENT,
    -- client-chosen; a second upload with the same key returns this row
    idempotency_key  TEXT NOT NULL UNIQUE,
    -- sha256 over the canonical meta and every part's sha256: same key + other content = 409
    content_sha256   TEXT NOT NULL,
    robot_id         TEXT NOT NULL REFERENCES robots(id),
    model_version    TEXT,
    background       TEXT,
    started_at_ms    INTEGER NOT NULL,
    finished_at_ms   INTEGER NOT NULL,
    received_at_ms   INTEGER NOT NULL,
    -- the InteractionMeta exactly as accepted (JSON)
    meta_json        TEXT NOT NULL,
    num_cameras      INTEGER NOT NULL
);
CREATE INDEX interactions_robot ON interactions(robot_id, id);
CREATE INDEX interactions_model ON interactions(model_version, id);
CREATE INDEX interactions_background ON interactions(background, id);
CREATE INDEX interactions_started ON interactions(started_at_ms);

CREATE TABLE views (
    interaction_id INTEGER NOT NULL REFERENCES interactions(id) ON DELETE CASCADE,
    camera         INTEGER NOT NULL,
    width          INTEGER NOT NULL,
    height         INTEGER NOT NULL,
    before_sha256  TEXT NOT NULL,
    lifted_sha256  TEXT NOT NULL,
    after_sha256   TEXT NOT NULL,
    -- media type of the uploaded images (image/png or image/jpeg)
    media_type     TEXT NOT NULL,
    pick_x         REAL NOT NULL,
    pick_y         REAL NOT NULL,
    place_x        REAL NOT NULL,
    place_y        REAL NOT NULL,
    PRIMARY KEY (interaction_id, camera)
);

CREATE TABLE labels (
    -- also the COCO image/annotation id of the example in /dataset/coco
    id             INTEGER PRIMARY KEY AUTOINCREMENT,
    interaction_id INTEGER NOT NULL,
    camera         INTEGER NOT NULL,
    -- pick: before vs lifted, mask on `before`; place: lifted vs after, mask on `after`
    kind           TEXT NOT NULL CHECK (kind IN ('pick', 'place')),
    outcome        TEXT NOT NULL CHECK (outcome IN ('positive', 'negative')),
    reason         TEXT NOT NULL,
    area           INTEGER NOT NULL,
    -- COCO bbox [x,y,w,h] and compressed RLE of the mask (JSON); NULL when no component
    bbox_json      TEXT,
    rle_json       TEXT,
    -- the mask as a PNG blob; NULL when no component
    mask_sha256    TEXT,
    threshold      REAL NOT NULL,
    noise_sigma    REAL NOT NULL,
    -- labeler version + parameter hash (LabelConfig::fingerprint)
    labeler        TEXT NOT NULL,
    UNIQUE (interaction_id, camera, kind),
    FOREIGN KEY (interaction_id, camera) REFERENCES views(interaction_id, camera) ON DELETE CASCADE
);
CREATE INDEX labels_outcome ON labels(camera, kind, outcome, interaction_id);
