/* mbed NXP LPC1768: 512 KiB flash at 0, 32 KiB local SRAM at 0x10000000 (UM10360 ch. 2).
   The vector table opens the flash; the stack grows down from the top of the SRAM. */
ENTRY(reset_handler)

MEMORY
{
    FLASH (rx) : ORIGIN = 0x00000000, LENGTH = 512K
    RAM (rwx)  : ORIGIN = 0x10000000, LENGTH = 32K
}

_stack_top = ORIGIN(RAM) + LENGTH(RAM);
_min_stack = 2K;

SECTIONS
{
    .vectors :
    {
        KEEP(*(.vectors))
        FILL(0xFFFFFFFF); /* erased flash up to the CRP word */
        . = 0x2FC;
    } > FLASH

    /* The boot ROM reads the code-read-protection word at 0x2FC: CRP1-3 (0x12345678,
       0x87654321, 0x43218765) lock out SWD and ISP, NO_ISP (0x4E697370) the ISP loader.
       This section holds it at 0xFFFFFFFF (no protection) so that nothing else can ever be
       placed there. */
    .crp 0x2FC :
    {
        LONG(0xFFFFFFFF)
    } > FLASH

    .text :
    {
        *(.text*)
        *(.rodata*)
        . = ALIGN(4);
    } > FLASH

    .ARM.exidx : { *(.ARM.exidx*) } > FLASH

    _data_load = LOADADDR(.data);
    .data :
    {
        . = ALIGN(4);
        _data_start = .;
        *(.data*)
        . = ALIGN(4);
        _data_end = .;
    } > RAM AT > FLASH

    .bss (NOLOAD) :
    {
        . = ALIGN(4);
        _bss_start = .;
        *(.bss*)
        *(COMMON)
        . = ALIGN(4);
        _bss_end = .;
    } > RAM

    ASSERT(_bss_end + _min_stack <= _stack_top, "no room left for the stack")
    ASSERT(ADDR(.crp) == 0x2FC && SIZEOF(.crp) == 4, "the CRP word is not at 0x2FC")
}
