from aracmm.cli import main

main()
