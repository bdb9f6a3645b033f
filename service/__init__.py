"""The HTTP microservice: FastAPI app, schemas, dynamic batcher, metrics, settings, CLI, client."""
