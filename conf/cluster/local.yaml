# An embedded Ray on this machine's cores.
mode: local
