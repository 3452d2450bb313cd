"""Entry points (Hydra) and Ray orchestration. No algorithm lives here."""
