# Station host image: the Relief daemon with its runtime dependencies.
# Build from the repository root:  docker build -f docker/Dockerfile -t relief .
FROM python:3.11-slim-bookworm
RUN apt-get update \
 && apt-get install -y --no-install-recommends sane-utils libsane1 libusb-1.0-0 libgl1 libglib2.0-0 \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/relief
COPY pyproject.toml README.md ./
COPY algorithms algorithms
COPY drivers drivers
COPY server server
RUN pip install --no-cache-dir .
ENV RELIEF_DATA=/var/lib/relief
VOLUME /var/lib/relief
EXPOSE 8470
# Bind to all interfaces inside the container; publish the port on the host's loopback or line network only.
CMD ["relief", "serve", "--host", "0.0.0.0", "--port", "8470", "--data", "/var/lib/relief"]
