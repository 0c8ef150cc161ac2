"""The app behind ``hitl-app serve`` (see :mod:`hitl_app.serve.app`).

Empty on purpose: importing :mod:`hitl_app.serve.conductor` or :mod:`hitl_app.serve.state`
must not import viser.
"""
