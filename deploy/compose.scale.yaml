# The rows in PostgreSQL and the images in an S3-compatible bucket (MinIO), with two server
# replicas behind ports 8080 and 8081:
#   docker compose -f deploy/compose.yaml -f deploy/compose.scale.yaml up
# Each replica has a data volume of its own: the model files are in the bucket too, and a
# replica fetches a version it has not seen from there.
x-scale-env: &scale-env
  COMMONFATE_DATABASE_URL: postgres://commonfate:commonfate@postgres:5432/commonfate
  COMMONFATE_BLOBS: s3://commonfate/blobs
  AWS_ENDPOINT: http://minio:9000
  AWS_ALLOW_HTTP: "true"
  AWS_DEFAULT_REGION: us-east-1
  AWS_ACCESS_KEY_ID: commonfate
  AWS_SECRET_ACCESS_KEY: commonfate-secret
services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: commonfate
      POSTGRES_PASSWORD: commonfate
      POSTGRES_DB: commonfate
    volumes: ["postgres-data:/var/lib/postgresql/data"]
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "commonfate", "-d", "commonfate"]
      interval: 2s
      retries: 30
  minio:
    image: minio/minio
    command: server /data
    environment:
      MINIO_ROOT_USER: commonfate
      MINIO_ROOT_PASSWORD: commonfate-secret
    volumes: ["minio-data:/data"]
  minio-bucket:
    image: minio/mc
    depends_on: [minio]
    entrypoint: >
      sh -c "until mc alias set local http://minio:9000 commonfate commonfate-secret; do sleep 1; done;
             mc mb --ignore-existing local/commonfate"
  server:
    depends_on:
      postgres: { condition: service_healthy }
      minio-bucket: { condition: service_completed_successfully }
    environment: *scale-env
  server-2:
    build: { context: .., dockerfile: deploy/Dockerfile, target: server }
    depends_on:
      postgres: { condition: service_healthy }
      minio-bucket: { condition: service_completed_successfully }
    environment:
      <<: *scale-env
      COMMONFATE_WORKER_TOKENS: demo-worker-token
      COMMONFATE_ADMIN_TOKENS: demo-admin-token
      COMMONFATE_UPDATE_INTERVAL: "100"
      COMMONFATE_LOG_JSON: "true"
    ports: ["8081:8080"]
    volumes: ["server-2-data:/var/lib/commonfate"]
volumes:
  server-2-data: {}
  postgres-data: {}
  minio-data: {}
