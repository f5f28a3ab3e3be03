# Several replicas of sdpgd-server sharing one PostgreSQL database, behind one address.
#   docker compose -f deploy/docker-compose.yml up --build
#   docker compose -f deploy/docker-compose.yml --profile load up load-client
name: sdpgd

x-server: &server
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  image: sdpgd:latest
  command: ["serve"]
  environment:
    SDPGD_HTTP_ADDR: 0.0.0.0:8080
    SDPGD_GRPC_ADDR: 0.0.0.0:50051
    SDPGD_DATABASE_URL: postgres://sdpgd:sdpgd@postgres:5432/sdpgd
    SDPGD_WORKERS: "2"
    SDPGD_LEASE_S: "30"
    SDPGD_AUTH_TOKEN: ${SDPGD_AUTH_TOKEN:-change-me}
    RUST_LOG: info
  depends_on:
    postgres:
      condition: service_healthy
  healthcheck:
    test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8080/readyz"]
    interval: 10s
    timeout: 3s
    retries: 3
  stop_grace_period: 40s
  restart: unless-stopped

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: sdpgd
      POSTGRES_PASSWORD: sdpgd
      POSTGRES_DB: sdpgd
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U sdpgd -d sdpgd"]
      interval: 5s
      timeout: 3s
      retries: 10

  server-1:
    <<: *server
  server-2:
    <<: *server

  # One address for both replicas: HTTP on 8080, gRPC (HTTP/2) on 50051.
  gateway:
    image: nginx:1.27
    volumes:
      - ./nginx.conf:/etc/nginx/templates/sdpgd.conf.template:ro
    ports:
      - "8080:8080"
      - "50051:50051"
    depends_on:
      - server-1
      - server-2

  # Optional: drive the replicas with the bundled load client through the gateway (its bearer
  # token from SDPGD_AUTH_TOKEN, as `--token`).
  load-client:
    image: sdpgd:latest
    profiles: ["load"]
    entrypoint: ["/usr/local/bin/sdpgd"]
    command: ["load", "--server", "http://gateway:8080", "--concurrency", "8", "--jobs", "200"]
    environment:
      SDPGD_AUTH_TOKEN: ${SDPGD_AUTH_TOKEN:-change-me}
    depends_on:
      - gateway

volumes:
  pgdata:
