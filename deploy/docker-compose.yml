# docker compose -f deploy/docker-compose.yml up --build
services:
  placemap:
    build:
      context: ..
      dockerfile: Dockerfile
    image: placemap:0.1.0
    ports:
      - "8080:8080"
      - "50051:50051"
    environment:
      PLACEMAP_ADMIN_KEYS: ${PLACEMAP_ADMIN_KEYS:?set PLACEMAP_ADMIN_KEYS}
      PLACEMAP_READ_KEYS: ${PLACEMAP_READ_KEYS:-}
    volumes:
      - placemap-data:/data
    stop_signal: SIGTERM
    stop_grace_period: 60s
    restart: unless-stopped
volumes:
  placemap-data:
