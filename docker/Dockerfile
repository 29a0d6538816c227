# riskspace server image. Build from the repository root:
#   docker build -f docker/Dockerfile -t riskspace .
# Run (UI on :8080, API on :8000; bound beyond loopback inside the container, so the API asks
# for the token printed at start, or set RISKSPACE_TOKEN):
#   docker run --rm -p 127.0.0.1:8080:8080 -p 127.0.0.1:8000:8000 riskspace
# Real drives: pass the serial devices through and mount the drives file, e.g.
#   docker run --rm --device /dev/ttyUSB0 --device /dev/ttyUSB1 -v $PWD/drives.toml:/cfg/drives.toml:ro \
#     -p 127.0.0.1:8080:8080 -p 127.0.0.1:8000:8000 riskspace serve --host 0.0.0.0 --drives /cfg/drives.toml
# (the container user needs the devices' group, usually dialout: add --group-add dialout).
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml setup.py README.md ./
COPY app ./app
COPY robot_description ./robot_description
COPY static ./static
RUN pip install --no-cache-dir .
ENV NUMBA_CACHE_DIR=/tmp/numba-cache
EXPOSE 8080 8000
ENTRYPOINT ["riskspace"]
CMD ["serve", "--host", "0.0.0.0"]
