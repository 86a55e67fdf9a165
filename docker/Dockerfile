# dmp-coach: one image for the Python processes (service, robot sims, API).
# Built from the repository root:  docker build -f docker/Dockerfile -t dmp-coach .
# (docker/compose.yaml does this for you.)

# --- the dashboard (static files served by the API at /) ---------------------------------
FROM node:22-slim AS web
WORKDIR /web
COPY client_web/package.json client_web/package-lock.json ./
RUN npm ci --no-audit --no-fund
COPY client_web/ ./
RUN rm -rf node_modules/.vite dist && npm run build

# --- the Python services ------------------------------------------------------------------
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    # The behaviours database (the volume below).
    DMP_COACH_DATA_DIR=/data
WORKDIR /app

# Dependencies first (cached layer): exact versions from requirements.lock.
COPY pyproject.toml requirements.lock README.md* ./
COPY server/__init__.py server/__init__.py
COPY robot_sim/__init__.py robot_sim/__init__.py
RUN pip install -c requirements.lock -e . && rm -rf server robot_sim

# The code (editable install: client_web/ and data files stay beside the packages).
COPY server/ server/
COPY robot_sim/ robot_sim/
COPY client_web/ client_web/
COPY --from=web /web/dist/ client_web/dist/
RUN pip install -c requirements.lock --no-deps -e . \
    && useradd --create-home --uid 1000 coach \
    && mkdir -p /data && chown coach:coach /data
USER coach
VOLUME ["/data"]
EXPOSE 8000 7000-7009
ENTRYPOINT ["dmp-coach"]
CMD ["--help"]
