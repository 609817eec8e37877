# Conda environment for cluster users deploying with `snakemake --sdm conda`.
# Same pins as envs/requirements.txt; the heavy packages come from PyPI so versions match exactly.
name: semval
channels:
  - conda-forge
  - nodefaults
dependencies:
  - python=3.11
  - pip
  - libusb
  - pip:
      - snakemake==9.27.1
      - snakemake-executor-plugin-slurm==2.8.0
      - pycolmap==4.2.1
      - onnxruntime==1.31.1
      - opencv-python-headless==5.0.0.93
      - open3d==0.20.0
      - numpy==2.4.6
      - pandas==3.1.1
      - pyarrow==26.0.1
      - matplotlib==3.11.2
      - pillow==13.0.0
      - PyYAML==6.0.4
      - jsonschema==4.26.0
      - tqdm==4.70.1
      - -e ..
