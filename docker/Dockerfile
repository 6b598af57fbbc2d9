# flipteam: one image for every role (router, plant, operator, arbiter); the role is the command.
#   docker build -f docker/Dockerfile -t flipteam .      (from the repository root)
#   docker run --rm flipteam router --listen tcp/0.0.0.0:7447
# Nothing secret is baked in: Zenoh credentials, ACLs and MAVLink signing keys are mounted at run
# time (compose secrets or volumes; see docker/README.md).

FROM python:3.12-slim AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY arbiter ./arbiter
COPY plant_sim ./plant_sim
COPY operator_sim ./operator_sim
RUN pip wheel --no-cache-dir --no-deps --wheel-dir /wheels .

FROM python:3.12-slim
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLBACKEND=Agg
COPY --from=build /wheels /wheels
# The project's own wheel; its dependencies come from PyPI at the ranges pyproject.toml gives.
RUN pip install --no-cache-dir /wheels/*.whl \
    && rm -rf /wheels \
    && groupadd --system --gid 10001 flipteam \
    && useradd --no-log-init --system --uid 10001 --gid 10001 --home-dir /home/flipteam --create-home flipteam
USER 10001:10001
WORKDIR /home/flipteam
# Zenoh router; the arbiter's MAVLink port (the vehicle sends its telemetry there).
EXPOSE 7447/tcp 14540/udp
# No image-level check: one image serves four roles, and each role's check differs (router admits
# a session, arbiter/operator hold their liveliness tokens, telemetry flows). compose.yaml gives
# each service its own `python -m arbiter.tools.health ...`.
HEALTHCHECK NONE
ENTRYPOINT ["flipteam"]
CMD ["--help"]
