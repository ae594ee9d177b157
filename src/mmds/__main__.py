from mmds.cli import main

main()
