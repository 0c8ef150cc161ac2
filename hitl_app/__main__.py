from hitl_app.cli import main

if __name__ == "__main__":  # not when a spawned session process imports it as __mp_main__
    raise SystemExit(main())
