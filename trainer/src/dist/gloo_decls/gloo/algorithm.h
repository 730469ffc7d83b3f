// Declarations only (see rendezvous/store.h for why this folder exists).
#pragma once
