/* lpc-checksum FILE.elf: write the LPC17xx boot ROM's checksum into vector 7 (address 0x1C)
   of the linked firmware: the two's complement of the sum of vectors 0-6, so that the first
   eight words sum to 0. Without it the boot ROM stays in the ISP bootloader instead of
   running the firmware. Patching the .elf (the .bin is copied from it) puts the checksum in
   both images, so a debugger that flashes the .elf boots too. */
#include <stdint.h>
#include <stdio.h>
#include <string.h>

#define VECTOR_BYTES 32u
#define CHECKSUM_ADDRESS 0x1Cu

static uint32_t le32(const uint8_t *p)
{
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}

static uint16_t le16(const uint8_t *p) { return (uint16_t)(p[0] | p[1] << 8); }

/* The file offset of flash address 0 in a 32-bit little-endian ARM ELF: the section
   that holds the vector table. */
static int vectors_offset(FILE *f, long *offset)
{
    uint8_t eh[52];
    if (fseek(f, 0, SEEK_SET) != 0 || fread(eh, 1, sizeof eh, f) != sizeof eh)
        return -1;
    if (memcmp(eh, "\x7f" "ELF", 4) != 0 || eh[4] != 1 || eh[5] != 1 || le16(eh + 18) != 40)
        return -1; /* not ELF32, little-endian, EM_ARM */
    uint32_t shoff = le32(eh + 32);
    uint16_t shentsize = le16(eh + 46), shnum = le16(eh + 48);
    for (uint16_t i = 0; i < shnum; i++) {
        uint8_t sh[40];
        if (fseek(f, (long)(shoff + (uint32_t)i * shentsize), SEEK_SET) != 0 ||
            fread(sh, 1, sizeof sh, f) != sizeof sh)
            return -1;
        uint32_t type = le32(sh + 4), flags = le32(sh + 8), addr = le32(sh + 12);
        uint32_t off = le32(sh + 16), size = le32(sh + 20);
        if (type == 1 /* PROGBITS */ && (flags & 2u) /* ALLOC */ && addr == 0 &&
            size >= VECTOR_BYTES) {
            *offset = (long)off;
            return 0;
        }
    }
    return -1;
}

int main(int argc, char **argv)
{
    if (argc != 2) {
        fprintf(stderr, "usage: lpc-checksum FILE.elf\n");
        return 2;
    }
    FILE *f = fopen(argv[1], "r+b");
    long base = 0;
    if (!f) {
        perror(argv[1]);
        return 1;
    }
    if (vectors_offset(f, &base) != 0) {
        fprintf(stderr, "%s: not an ARM ELF with a vector table at address 0\n", argv[1]);
        fclose(f);
        return 1;
    }
    uint8_t head[VECTOR_BYTES];
    if (fseek(f, base, SEEK_SET) != 0 || fread(head, 1, sizeof head, f) != sizeof head) {
        perror(argv[1]);
        fclose(f);
        return 1;
    }
    uint32_t sum = 0;
    for (unsigned i = 0; i < 7; i++)
        sum += le32(head + 4 * i);
    uint32_t check = 0u - sum;
    uint8_t word[4] = {(uint8_t)check, (uint8_t)(check >> 8), (uint8_t)(check >> 16),
                       (uint8_t)(check >> 24)};
    if (fseek(f, base + (long)CHECKSUM_ADDRESS, SEEK_SET) != 0 || fwrite(word, 1, 4, f) != 4 ||
        fclose(f) != 0) {
        perror(argv[1]);
        return 1;
    }
    printf("%s: vector 7 = 0x%08X\n", argv[1], check);
    return 0;
}
