"""`python -m pipelines`: the `map` program (``pipelines.cli``)."""

from pipelines.cli import app

if __name__ == "__main__":
    app(prog_name="map")
