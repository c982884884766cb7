/* CH32V203C8: 64 KB flash linked at its boot alias 0, 20 KB SRAM (spec §1.3, §2.1).
 * The last 8 KB of flash are two data sectors, the boot tally and the settings (flash.c), so code
 * gets 56 KB. */
ENTRY(_start)

MEMORY
{
    FLASH (rx) : ORIGIN = 0x00000000, LENGTH = 56K
    DATA  (r)  : ORIGIN = 0x0000E000, LENGTH = 8K
    RAM   (rw) : ORIGIN = 0x20000000, LENGTH = 20K
}

__stack_size = 2048;

SECTIONS
{
    .init : { KEEP(*(.init)) } >FLASH

    .vector : ALIGN(4) { KEEP(*(.vector)) . = ALIGN(64); } >FLASH

    .text : ALIGN(4)
    {
        *(.text .text.*)
        *(.rodata .rodata.*)
        *(.srodata .srodata.*)
        . = ALIGN(4);
    } >FLASH

    .data : ALIGN(4)
    {
        _data_vma = .;
        *(.data .data.*)
        . = ALIGN(8);
        PROVIDE(__global_pointer$ = . + 0x800);
        *(.sdata .sdata.*)
        . = ALIGN(4);
        _edata = .;
    } >RAM AT>FLASH
    _data_lma = LOADADDR(.data);

    .bss (NOLOAD) : ALIGN(4)
    {
        _sbss = .;
        *(.sbss .sbss.*)
        *(.bss .bss.*)
        *(COMMON)
        . = ALIGN(4);
        _ebss = .;
    } >RAM

    .stack ORIGIN(RAM) + LENGTH(RAM) - __stack_size (NOLOAD) :
    {
        . = . + __stack_size;
        _eusrstack = .;
    } >RAM

    /DISCARD/ : { *(.eh_frame .eh_frame.*) *(.comment) }
}
