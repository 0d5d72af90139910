# The server and one simulated robot:  docker compose -f deploy/compose.yaml up
# The server starts from an untrained model directory the first time it trains (scheduler);
# until a model exists /segment answers 503 and the worker explores with random picks.
services:
  server:
    build: { context: .., dockerfile: deploy/Dockerfile, target: server }
    environment:
      COMMONFATE_WORKER_TOKENS: demo-worker-token
      COMMONFATE_ADMIN_TOKENS: demo-admin-token
      COMMONFATE_UPDATE_INTERVAL: "100"
      COMMONFATE_LOG_JSON: "true"
    ports: ["8080:8080"]
    volumes: ["server-data:/var/lib/commonfate"]
  sim-worker:
    build: { context: .., dockerfile: deploy/Dockerfile, target: worker }
    depends_on: [server]
    environment:
      COMMONFATE_SERVER: http://server:8080
      COMMONFATE_TOKEN: demo-worker-token
      COMMONFATE_ROBOT: sim
      COMMONFATE_SEED: "1"
    volumes: ["worker-spool:/var/lib/commonfate-worker"]
volumes:
  server-data: {}
  worker-spool: {}
