"""Deployment files: the compose file parses and names what the README describes."""

from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[2]


def test_compose_file_names_services_and_shared_volume():
    compose = yaml.safe_load((REPO / "docker-compose.yml").read_text())
    services = compose["services"]
    assert set(services) == {"api", "worker"}
    assert "stereotwin-data" in compose["volumes"]
    for name, svc in services.items():
        assert "stereotwin-data:/data" in svc["volumes"], name
        assert svc["stop_signal"] == "SIGTERM" and svc["stop_grace_period"], name
        assert svc["healthcheck"]["test"], name
        assert svc["environment"]["STEREOTWIN_DATA_DIR"] == "/data"
    assert services["api"]["build"]["dockerfile"] == "deploy/Dockerfile"
    assert services["worker"]["command"][:3] == ["python", "-m", "worker"]
    assert services["worker"]["depends_on"]["api"]["condition"] == "service_healthy"


def test_dockerfile_installs_cpu_torch_first():
    text = (REPO / "deploy" / "Dockerfile").read_text()
    assert text.splitlines()[2].startswith("FROM python:3.11-slim") or "FROM python:3.11-slim" in text
    torch_line = text.index("download.pytorch.org/whl/cpu")
    assert torch_line < text.index("pip install -e .")


def test_systemd_units():
    api = (REPO / "deploy" / "systemd" / "stereotwin-api.service").read_text()
    worker = (REPO / "deploy" / "systemd" / "stereotwin-worker@.service").read_text()
    assert "uvicorn app.main:app" in api and "KillSignal=SIGTERM" in api
    assert "-m worker" in worker and "%i" in worker and "TimeoutStopSec=" in worker


def test_readme_describes_the_compose_services_and_volume():
    readme = (REPO / "README.md").read_text()
    compose = yaml.safe_load((REPO / "docker-compose.yml").read_text())
    for name in compose["services"]:
        assert f"`{name}`" in readme, name
    for volume in compose["volumes"]:
        assert f"`{volume}`" in readme, volume
    assert "docker compose up" in readme
