-- The sha256 of each file of a model version, as a JSON object {"trunk.onnx": "<hex>", …}.
-- When the blobs are in a bucket, each file is also stored there as a blob under that name
-- before the row is inserted, so a server without the version's directory fetches it.
-- NULL for versions registered before this column existed.
ALTER TABLE model_versions ADD COLUMN files_json TEXT;
