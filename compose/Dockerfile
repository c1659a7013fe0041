# One image for every service; the command chooses the service (see docker-compose.yml).
FROM python:3.11-slim
WORKDIR /opt/flipper
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
COPY compose ./compose
RUN pip install --no-cache-dir . && useradd --system flipper
USER flipper
ENV FLIPPER_CONFIG=/opt/flipper/compose/hosts.toml
CMD ["flipper-router", "--help"]
