"""The JSON API, one router per resource, and the HTML pages (see :func:`app.web.main.create_app`)."""

from . import exports, fits, jobs, label_sets, pages, pairs, projects, reviews, runs, viewer

ROUTERS = (projects.router, pairs.router, fits.router, reviews.router, label_sets.router, jobs.router,
           exports.router, runs.router, viewer.router, pages.router)
"""Every router, in the order /docs lists them."""
