# The toatrack image: every service but the router (compose.yaml uses eclipse/zenoh for it).
#   docker build -f docker/Dockerfile -t toatrack:latest .
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app
COPY pyproject.toml README.md ./
COPY src ./src
RUN pip install . && useradd --create-home toatrack && mkdir -p /runs && chown toatrack /runs
USER toatrack
VOLUME ["/runs"]
# compose.yaml gives the command: python -m toatrack.services.<service> ...
ENTRYPOINT []
CMD ["toatrack", "--help"]
