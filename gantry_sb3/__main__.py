from gantry_sb3.cli.app import main

main()
