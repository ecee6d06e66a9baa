# Two replicas over one PostgreSQL, behind nginx (REST on 8080, gRPC on
# 50051): docker compose -f deploy/compose-replicated.yml up --build
services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: placemap
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}
      POSTGRES_DB: placemap
    volumes:
      - placemap-db:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "placemap", "-d", "placemap"]
      interval: 2s
      timeout: 2s
      retries: 30
    restart: unless-stopped
  placemap-a: &replica
    build:
      context: ..
      dockerfile: Dockerfile
    image: placemap:0.1.0
    command: ["serve", "--rest-addr", "0.0.0.0:8080", "--grpc-addr", "0.0.0.0:50051"]
    environment:
      PLACEMAP_STORE: postgres://placemap:${POSTGRES_PASSWORD}@postgres:5432/placemap?sslmode=disable
      PLACEMAP_ADMIN_KEYS: ${PLACEMAP_ADMIN_KEYS:?set PLACEMAP_ADMIN_KEYS}
      PLACEMAP_READ_KEYS: ${PLACEMAP_READ_KEYS:-}
    depends_on:
      postgres:
        condition: service_healthy
    stop_signal: SIGTERM
    stop_grace_period: 60s
    restart: unless-stopped
  placemap-b: *replica
  front:
    image: nginx:1.27
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    ports:
      - "8080:8080"
      - "50051:50051"
    depends_on:
      - placemap-a
      - placemap-b
    restart: unless-stopped
volumes:
  placemap-db:
