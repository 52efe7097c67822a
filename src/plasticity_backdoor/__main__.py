from plasticity_backdoor.cli import main

raise SystemExit(main())
