"""Locust scenario for the service: ``locust -f benchmarks/locustfile.py --host http://127.0.0.1:8000``
(locust is not a project dependency). Bodies are the synthetic ones of ``dwam loadtest``."""

from locust import HttpUser, between, task

from service.loadtest import synthetic_bodies


class DrivingClient(HttpUser):
    wait_time = between(0.0, 0.05)

    def on_start(self) -> None:
        self.bodies = synthetic_bodies(self.client.get("/v1/model").json())

    @task(8)
    def plan(self) -> None:
        self.client.post("/v1/plan", json=self.bodies["plan"], name="/v1/plan")

    @task(1)
    def imagine(self) -> None:
        self.client.post("/v1/imagine", json=self.bodies["imagine"], name="/v1/imagine")

    @task(1)
    def surprise(self) -> None:
        self.client.post("/v1/surprise", json=self.bodies["surprise"], name="/v1/surprise")
