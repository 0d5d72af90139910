# The rows in PostgreSQL instead of the embedded SQLite file:
#   docker compose -f deploy/compose.yaml -f deploy/compose.postgres.yaml up
# Blobs and model files stay in the server's volume (server-data).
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
  server:
    depends_on:
      postgres: { condition: service_healthy }
    environment:
      COMMONFATE_DATABASE_URL: postgres://commonfate:commonfate@postgres:5432/commonfate
volumes:
  postgres-data: {}
