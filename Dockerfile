# One image for every swarmemu process; docker-compose.yml picks the command.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
WORKDIR /app
COPY pyproject.toml README.md ./
COPY emulator ./emulator
COPY agent ./agent
COPY world ./world
COPY netem ./netem
COPY dashboard ./dashboard
COPY sensing ./sensing
COPY scenarios ./scenarios
RUN pip install --no-cache-dir .
# SIGTERM is how compose stops a container: every swarmemu process finishes cleanly on it
STOPSIGNAL SIGTERM
ENTRYPOINT ["swarmemu"]
CMD ["--help"]
