from gantry_sb3.cli import main

main()
