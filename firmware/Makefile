# polarfuse polarizer controller firmware.
#   make            cross-build build/ch32/polarctl.{elf,bin,hex} and print flash/RAM use
#   make host       build/host/libpolarcore.so, the core for the simulated controller
#   make test       C unit tests + fuzz against the host HAL (plain and sanitized), the USB driver
#                   the step timer and the flash code against register models, then the cross build
CORE_SRC := core/pf_core.c core/pf_cmds.c core/pf_motion.c core/pf_cal.c core/pf_fmt.c core/pf_ring.c
HOST_SRC := host/hal_host.c
CH32_SRC := ch32/hal_ch32.c ch32/step_timer.c ch32/flash.c ch32/usb_cdc.c ch32/vectors.c ch32/libc_min.c
CH32_ASM := ch32/startup.S

B        := build
HOST_CC  ?= cc
HOST_CFLAGS := -std=c11 -O2 -g -Wall -Wextra -Werror -Wshadow -Wstrict-prototypes \
               -Wimplicit-fallthrough -Icore -Ihost

CROSS    ?= riscv64-unknown-elf-
XCC      := $(CROSS)gcc
# Compile with zicsr for the CSR instructions, link with plain rv32imac so that the rv32 multilib
# (libgcc for 64-bit divides) is picked (ch32v203.md §1.1, pitfall 1).
XCFLAGS  := -march=rv32imac_zicsr -mabi=ilp32 -Os -g -std=c11 -ffreestanding -ffunction-sections \
            -fdata-sections -fno-tree-loop-distribute-patterns -msmall-data-limit=8 -Wall -Wextra -Werror -Werror=attributes \
            -Wshadow -Wimplicit-fallthrough -Icore -Ich32
XLDFLAGS := -march=rv32imac -mabi=ilp32 -nostdlib -nostartfiles -T ch32/ch32v203.ld \
            -Wl,--gc-sections -Wl,-Map=$(B)/ch32/polarctl.map -Wl,--no-warn-rwx-segments
FLASH_MAX := 65536
RAM_MAX   := 20480

.PHONY: all host test unit unit-san usb step-timer flash clean

all: $(B)/ch32/polarctl.bin $(B)/ch32/polarctl.hex size

host: $(B)/host/libpolarcore.so

$(B)/host/libpolarcore.so: $(CORE_SRC) $(HOST_SRC) $(wildcard core/*.h host/*.h) Makefile
	@mkdir -p $(@D)
	$(HOST_CC) $(HOST_CFLAGS) -fPIC -shared -o $@ $(CORE_SRC) $(HOST_SRC)

TEST_SRC := tests/test_main.c tests/test_core.c tests/test_motion.c tests/test_fuzz.c tests/host_io.c
TEST_DEPS := $(TEST_SRC) tests/ptest.h tests/host_io.h $(CORE_SRC) $(HOST_SRC) \
             $(wildcard core/*.h host/*.h) Makefile

$(B)/host/pf_tests: $(TEST_DEPS)
	@mkdir -p $(@D)
	$(HOST_CC) $(HOST_CFLAGS) -Itests -o $@ $(TEST_SRC) $(CORE_SRC) $(HOST_SRC) -lm

# The same tests under AddressSanitizer and UndefinedBehaviorSanitizer: the fuzz test then also
# proves no out-of-bounds access or overflow, not only no crash.
$(B)/host/pf_tests_san: $(TEST_DEPS)
	@mkdir -p $(@D)
	$(HOST_CC) $(HOST_CFLAGS) -O1 -fsanitize=address,undefined -fno-sanitize-recover=all \
	    -fno-omit-frame-pointer -Itests -o $@ $(TEST_SRC) $(CORE_SRC) $(HOST_SRC) -lm

# Chip HAL files on the PC against register models of their peripherals (C++ only to intercept
# register writes), with the real core behind them: tests/test_usb.cpp (ch32/usb_cdc.c on USBD)
# tests/test_step_timer.cpp (ch32/step_timer.c on TIM3 and the step/dir driver) and
# tests/test_flash.cpp (ch32/flash.c on the FLASH controller and the two data sectors).
HOST_CXX ?= c++
HOST_CXXFLAGS := -std=c++17 -O1 -g -Wall -Wextra -Werror -fsanitize=address,undefined \
                 -fno-sanitize-recover=all -Icore -Ich32 -Itests
CORE_OBJ := $(patsubst core/%.c,$(B)/host/core/%.o,$(CORE_SRC))

$(B)/host/core/%.o: core/%.c $(wildcard core/*.h) Makefile
	@mkdir -p $(@D)
	$(HOST_CC) $(HOST_CFLAGS) -c -o $@ $<

$(B)/host/usb_tests: tests/test_usb.cpp ch32/usb_cdc.c $(CORE_OBJ)
$(B)/host/step_timer_tests: tests/test_step_timer.cpp ch32/step_timer.c $(B)/host/core/pf_motion.o
$(B)/host/flash_tests: tests/test_flash.cpp ch32/flash.c
$(B)/host/usb_tests $(B)/host/step_timer_tests $(B)/host/flash_tests: tests/ptest.h $(wildcard ch32/*.h core/*.h) Makefile | host-cxx
	$(HOST_CXX) $(HOST_CXXFLAGS) -o $@ $(filter %.cpp %.o,$^)

host-cxx:
	@command -v $(HOST_CXX) >/dev/null 2>&1 || sh ../.ci/system-deps g++

usb: $(B)/host/usb_tests
	$(B)/host/usb_tests

step-timer: $(B)/host/step_timer_tests
	$(B)/host/step_timer_tests

flash: $(B)/host/flash_tests
	$(B)/host/flash_tests

unit: $(B)/host/pf_tests
	$(B)/host/pf_tests

unit-san: $(B)/host/pf_tests_san
	$(B)/host/pf_tests_san

test: unit unit-san usb step-timer flash all

# ---- CH32V203 ----------------------------------------------------------------------------------
CH32_OBJ := $(patsubst %.c,$(B)/ch32/%.o,$(notdir $(CORE_SRC) $(CH32_SRC))) \
            $(patsubst %.S,$(B)/ch32/%.o,$(notdir $(CH32_ASM)))
vpath %.c core ch32
vpath %.S ch32

$(B)/ch32/%.o: %.c $(wildcard core/*.h ch32/*.h) Makefile | toolchain
	@mkdir -p $(@D)
	$(XCC) $(XCFLAGS) -c -o $@ $<

$(B)/ch32/%.o: %.S Makefile | toolchain
	@mkdir -p $(@D)
	$(XCC) $(XCFLAGS) -c -o $@ $<

$(B)/ch32/polarctl.elf: $(CH32_OBJ) ch32/ch32v203.ld
	$(XCC) $(XLDFLAGS) -o $@ $(CH32_OBJ) -lgcc

$(B)/ch32/polarctl.bin: $(B)/ch32/polarctl.elf
	$(CROSS)objcopy -O binary $< $@

$(B)/ch32/polarctl.hex: $(B)/ch32/polarctl.elf
	$(CROSS)objcopy -O ihex $< $@

# flash = code + read-only data + the initial values of .data; RAM = .data + .bss + stack.
size: $(B)/ch32/polarctl.elf
	@$(CROSS)size -A $< | awk -v fmax=$(FLASH_MAX) -v rmax=$(RAM_MAX) ' \
	    $$1 ~ /^\.(init|vector|text|rodata|srodata)/ { flash += $$2 } \
	    $$1 ~ /^\.(data|sdata)/ { flash += $$2; ram += $$2 } \
	    $$1 ~ /^\.(bss|sbss|stack)/ { ram += $$2 } \
	    END { printf "polarctl.elf: flash %d of %d bytes (%.1f%%), RAM %d of %d bytes (%.1f%%)\n", \
	          flash, fmax, 100*flash/fmax, ram, rmax, 100*ram/rmax; \
	          if (flash > fmax || ram > rmax) { print "firmware too big" > "/dev/stderr"; exit 1 } }'

toolchain:
	@command -v $(XCC) >/dev/null 2>&1 || sh ../.ci/system-deps gcc-riscv64-unknown-elf

clean:
	rm -rf $(B)

.PHONY: size toolchain host-cxx
