// aracmm_mega: the firmware's entry points (called from the sketch's setup() and loop()).
#ifndef ARACMM_FW_H
#define ARACMM_FW_H

void fw_setup(void);
void fw_loop(void);

#endif
