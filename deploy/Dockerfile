# One image for every mavnav program (sim, gcs, edge): the project installed with its CPU torch.
FROM python:3.11-slim
WORKDIR /app
ENV PYTHONUNBUFFERED=1 OMP_NUM_THREADS=1
COPY pyproject.toml README.md ./
COPY shared shared
COPY edge edge
COPY gcs gcs
COPY sim sim
COPY models models
COPY configs configs
RUN pip install --no-cache-dir "torch==2.13.0" --index-url https://download.pytorch.org/whl/cpu \
 && pip install --no-cache-dir .
ENTRYPOINT ["python", "-m"]
