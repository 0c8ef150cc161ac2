from hitl_app.cli import main

raise SystemExit(main())
