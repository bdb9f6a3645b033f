"""The service on Ray Serve (the optional ``ray`` extra): ``app`` holds the deployments,
``launch`` starts a local Ray instance for ``dwam serve --ray``."""
