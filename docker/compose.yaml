services:
  laser2vec:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: laser2vec:latest
    environment:
      POSTGRES_PASSWORD: laser2vec
      POSTGRES_DB: laser2vec
    ports:
      - "127.0.0.1:54329:5432"
    volumes:
      - laser2vec-data:/var/lib/postgresql/data
volumes:
  laser2vec-data:
