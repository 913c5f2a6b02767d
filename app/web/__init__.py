"""Blueprints, thin views: login and roles (auth), labeling (annotate), the dashboard (research), clips (media)."""
