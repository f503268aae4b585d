# The simavr test rig (Debian: apt-get install simavr libsimavr-dev libelf-dev).
CC ?= cc
CFLAGS ?= -O2 -g -Wall -Wextra
CPPFLAGS += -I/usr/include/simavr
LDLIBS = -lsimavrparts -lsimavr -lelf -lpthread -lutil

rig: rig.c
	$(CC) $(CPPFLAGS) $(CFLAGS) -o $@ $< $(LDLIBS)

clean:
	rm -f rig
.PHONY: clean
