"""The web labelling and inspection tool: :func:`create_app` (FastAPI: JSON API, pages), the
server's state and background jobs, the viser 3D view, and ``sfl serve``.

    main.py      create_app(settings): the app, its lifespan (viewer, jobs), routers, static files
    settings.py  SFL_* settings
    state.py     WebState (projects served, viewer, jobs) and the project registry
    jobs.py      background jobs: auto-label, re-optimise (streamed live), export
    viewer/      the 3D view: scene arrays, live stream, viser GUI
    routes/      one router per resource, the one error shape
    serve.py     `sfl serve`
"""
