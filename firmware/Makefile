# labd board firmware: the portable core (core/), the host build over a pty (host/) and the
# mbed LPC1768 bare-metal build (lpc1768/). See firmware/README.md.
#   make host      -> build/host/labd-board, build/host/fuzz-parser
#   make lpc1768   -> build/lpc1768/labd-board.elf, .bin, and a size report
CORE_SRC := core/board.c core/cobs.c core/crc16.c
CORE_HDR := core/board.h core/cobs.h core/crc16.h
WARN := -Wall -Wextra -Werror -Wshadow -Wconversion -Wno-sign-conversion
BUILD := build

.PHONY: all host lpc1768 clean
all: host lpc1768

# -- host ------------------------------------------------------------------------------------
HOST_CC ?= cc
HOST_CFLAGS := -std=c11 -O2 -g $(WARN)
host: $(BUILD)/host/labd-board $(BUILD)/host/fuzz-parser

$(BUILD)/host/labd-board: host/main.c $(CORE_SRC) $(CORE_HDR)
	@mkdir -p $(@D)
	$(HOST_CC) $(HOST_CFLAGS) -o $@ host/main.c $(CORE_SRC) -lpthread

# The fuzzer runs the core under the address and undefined-behaviour sanitizers.
$(BUILD)/host/fuzz-parser: host/fuzz.c $(CORE_SRC) $(CORE_HDR)
	@mkdir -p $(@D)
	$(HOST_CC) $(HOST_CFLAGS) -fsanitize=address,undefined -fno-sanitize-recover=all \
		-o $@ host/fuzz.c $(CORE_SRC)

clean:
	rm -rf $(BUILD)

# -- LPC1768 -----------------------------------------------------------------------------------
ARM_PREFIX ?= arm-none-eabi-
ARM_CC := $(ARM_PREFIX)gcc
ARM_OBJCOPY := $(ARM_PREFIX)objcopy
ARM_SIZE := $(ARM_PREFIX)size
ARM_FLAGS := -mcpu=cortex-m3 -mthumb -std=c11 -Os -g $(WARN) -ffunction-sections -fdata-sections \
	-ffreestanding
LPC_SRC := lpc1768/startup.c lpc1768/main.c lpc1768/outputs.c $(CORE_SRC)
LPC_HDR := lpc1768/regs.h lpc1768/outputs.h $(CORE_HDR)
LPC := $(BUILD)/lpc1768

lpc1768: $(LPC)/labd-board.elf $(LPC)/labd-board.bin
	@$(ARM_SIZE) $(LPC)/labd-board.elf | tee $(LPC)/size.txt

# The boot ROM runs user code only if vector 7 makes the first eight words sum to 0: it is
# written into the .elf (linked to a temporary name first, so a failed patch leaves no .elf).
$(LPC)/labd-board.elf: $(LPC_SRC) $(LPC_HDR) lpc1768/lpc1768.ld $(BUILD)/tools/lpc-checksum
	@mkdir -p $(@D)
	$(ARM_CC) $(ARM_FLAGS) -T lpc1768/lpc1768.ld -nostartfiles --specs=nano.specs \
		--specs=nosys.specs -Wl,--gc-sections -Wl,-Map=$(LPC)/labd-board.map -o $@.tmp $(LPC_SRC)
	$(BUILD)/tools/lpc-checksum $@.tmp
	mv $@.tmp $@

$(LPC)/labd-board.bin: $(LPC)/labd-board.elf
	$(ARM_OBJCOPY) -O binary $< $@

$(BUILD)/tools/lpc-checksum: lpc1768/checksum.c
	@mkdir -p $(@D)
	$(HOST_CC) $(HOST_CFLAGS) -o $@ $<
