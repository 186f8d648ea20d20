# Host build of the cutter firmware: the protocol core behind a pseudo-terminal.
#   make -C firmware/cutter host    -> firmware/cutter/build/cutter_host
# The Arduino Due sketch (cutter.ino) is built with arduino-cli, e.g.
#   arduino-cli compile --fqbn arduino:sam:arduino_due_x_dbg firmware/cutter
CXX ?= g++
CXXFLAGS ?= -O2 -g
WARN := -std=c++17 -Wall -Wextra -Werror -Wshadow -Wconversion -Wno-sign-conversion
BUILD := build

.PHONY: host clean
host: $(BUILD)/cutter_host

$(BUILD)/cutter_host: host_main.cpp cutter_core.cpp cutter_core.h Makefile
	@mkdir -p $(BUILD)
	$(CXX) $(WARN) $(CXXFLAGS) -o $@ host_main.cpp cutter_core.cpp

clean:
	rm -rf $(BUILD)
