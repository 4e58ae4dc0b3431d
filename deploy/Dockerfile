# One image for every role of a swarm: `dorl router`, `dorl agent`, `dorl swarm run`.
# Agents never import torch, so the image installs the core package only.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY dorl_runtime ./dorl_runtime
RUN pip install --no-cache-dir .
# Unprivileged at run time; the dataset is mounted read-only at /data.
RUN useradd --system --uid 10001 dorl
USER dorl
ENTRYPOINT ["dorl"]
CMD ["router", "--listen", "tcp/0.0.0.0:7447"]
