from sgpr_logs.cli import main

main()
